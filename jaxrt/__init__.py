"""jaxrt: a differentiable, jit-compiled Whitted ray tracer for the empirical shading model.

Data flows one way: scene file -> :class:`Scene` (static structure + parameters) -> camera
rays -> intersect -> shade -> recurse -> image; :func:`trace` and :func:`shade` are the
render's two passes, for many shadings of one trace.
"""

from . import _compat

_compat.apply()  # before JAX starts its backend: known miscompiles of the supported releases

from ._cache import CompileCounter as CompileCounter
from ._cache import cache_dir as cache_dir
from ._cache import enable_cache as enable_cache
from ._cache import Stored as Stored
from ._errors import SceneError as SceneError
from ._paths import PathError as PathError
from ._paths import parse_path as parse_path
from ._render import parameters as parameters
from ._render import render as render
from ._render import render_batch as render_batch
from ._render import batch_mismatch as batch_mismatch
from ._edge import auto_step as edge_step
from ._passes import Record as Record
from ._passes import ray_parameters as ray_parameters
from ._passes import search_route as search_route
from ._passes import shade as shade
from ._passes import trace as trace
from ._scene import COLOR_FIELDS as COLOR_FIELDS
from ._tricks import plain as plain
from ._scene import Scene as Scene
from ._scene import load_scene as load_scene
from ._scene import scene_from_dict as scene_from_dict
from ._obj import write_mtl as write_mtl
from . import optics as optics
from .io import load_image as load_image
from .io import save_image as save_image

__all__ = ["Scene", "SceneError", "load_scene", "scene_from_dict", "parameters", "render", "render_batch", "batch_mismatch", "edge_step", "trace", "shade", "Record", "ray_parameters", "search_route", "save_image", "load_image",
           "enable_cache", "cache_dir", "CompileCounter", "Stored", "parse_path", "PathError", "COLOR_FIELDS", "plain", "write_mtl"]
