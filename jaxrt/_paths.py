"""Parameter paths: ``"floor.rho"``, ``"floor.rho[1]"`` (one channel of a colour), ``"glass.eta"``,
``"lights[0].power"``, ``"ambient"``, ``"wood.rho"`` (a texture: every texel, shape (H, W, 3)); the one parser that ``render``'s overrides and ``fitting``
use."""

from __future__ import annotations

import re
from typing import Any, Mapping, Optional

import numpy as np

_PATH = re.compile(r"^(?P<base>.+?)(\[(?P<channel>\d+)\])?$")


class PathError(KeyError):
    """An unknown parameter path, or a channel that the parameter does not have."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def parse_path(path: str, params: Mapping[str, Any]) -> tuple[str, Optional[int]]:
    """``"floor.rho[1]"`` -> ``("floor.rho", 1)``, ``"glass.eta"`` -> ``("glass.eta", None)``,
    checked against ``params`` (a scene's parameters by path, :func:`jaxrt.parameters`).
    Surrounding blanks are ignored. Raises :class:`PathError` (a ``KeyError``) naming the valid
    paths for an unknown one, and for a channel of a number or a channel other than 0, 1, 2."""
    m = _PATH.match(path.strip()) if isinstance(path, str) else None
    base, channel = (m.group("base"), m.group("channel")) if m else (str(path), None)
    if base not in params:
        raise PathError(f"unknown parameter path {path!r}; valid paths: {', '.join(sorted(params))} "
                        "(a colour takes [0], [1] or [2] for one channel)")
    if channel is None:
        return base, None
    if np.ndim(params[base]) == 0:
        raise PathError(f"parameter {base!r} is a number; it has no channel [{channel}]")
    if np.ndim(params[base]) > 1:
        raise PathError(f"parameter {base!r} is a texture of shape {np.shape(params[base])}: its path names "
                        f"every texel at once, so it has no channel [{channel}]")
    if int(channel) > 2:
        raise PathError(f"parameter {path!r}: channel must be 0, 1 or 2")
    return base, int(channel)
