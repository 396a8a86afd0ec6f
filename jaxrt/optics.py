"""Public optics functions: mirror reflection, Snell refraction, dielectric Fresnel (exact, Schlick)."""

from ._optics import fresnel_exact as fresnel_exact
from ._optics import fresnel_schlick as fresnel_schlick
from ._optics import reflect as reflect
from ._optics import refract as refract

__all__ = ["reflect", "refract", "fresnel_exact", "fresnel_schlick"]
