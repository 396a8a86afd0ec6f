"""How sure a fit is (standard errors, conditioning, identifiability) and writing its results.

Standard errors are ``sqrt(diag(sigma^2 (J^T J)^-1))`` with ``J`` the Jacobian of the weighted
residuals with respect to the parameters *in user units* at the solution (so the chain rule
through the constraint maps is exact) and ``sigma^2 = RSS / (n - k)`` unless the noise level is
given. The pseudo-inverse is taken through the SVD of ``J`` (never the normal equations).

Identifiability is judged on scale-free quantities: each parameter's *characteristic change*
``s_i`` is 10% of its distance from its lower bound (at least 1% of an interval's width), and

* a parameter whose change by ``s_i`` moves no pixel by more than ``WEAK`` of the brightest
  target value is reported as not identifiable (nothing in the image depends on it);
* ``J diag(s)`` with a condition number of its ``J^T J`` above ``SINGULAR`` has a direction that the
  images do not determine; the parameters dominating that direction are named;
* a standard error above 5 ``s_i`` (half the value) is reported as poorly determined.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from jaxrt.io import atomic_write

from ._params import INTERVAL, Component, hint

WEAK = 1e-3
SINGULAR = 1e8


@dataclass
class Uncertainty:
    stderr: list
    cond: Optional[float]
    cond_scaled: Optional[float]
    covariance: Optional[list]
    sigma: Optional[float]
    warnings: list = field(default_factory=list)

    @classmethod
    def unknown(cls, k: int) -> "Uncertainty":
        return cls([None] * k, None, None, None, None, [])


def scales(comps: Sequence[Component], x) -> np.ndarray:
    """The characteristic change of each parameter (10% of its value above its lower bound)."""
    out = []
    for c, v in zip(comps, np.asarray(x, np.float64)):
        lo = c.constraint.lo
        floor = 0.1 * (c.constraint.hi - lo) if c.constraint.kind == INTERVAL else 1e-12
        out.append(0.1 * max(v - lo, floor))
    return np.asarray(out)


def _cond(s: np.ndarray) -> Optional[float]:
    """Condition number of J^T J from the singular values of J (None when singular)."""
    if s.size == 0 or s[-1] <= s[0] * 1e-150:
        return None
    return float((s[0] / s[-1]) ** 2)


def uncertainty(ev, comps: Sequence[Component], n_used: int, noise_sigma: Optional[float],
                targets: Sequence[np.ndarray], sqrtws: Sequence[np.ndarray]) -> Uncertainty:
    k = len(comps)
    names = [c.name for c in comps]
    J, r = np.asarray(ev.J, np.float64), np.asarray(ev.r, np.float64)
    warnings = []
    rss = float(r @ r)
    dof = n_used - k
    if noise_sigma is not None:
        sigma = float(noise_sigma)
    elif dof > 0:
        sigma = math.sqrt(rss / dof)
    else:
        sigma = None
        warnings.append(f"only {n_used} residuals for {k} unknowns: no standard errors")
    _, s, vt = np.linalg.svd(J, full_matrices=False)
    cond = _cond(s)
    tol = (s[0] if s.size else 0.0) * max(J.shape) * np.finfo(np.float64).eps
    ok = s > tol
    stderr = [None] * k
    cov = None
    if sigma is not None and s.size and s[0] > 0:
        v = vt[ok].T
        c = sigma ** 2 * (v / s[ok] ** 2) @ v.T
        undetermined = np.any(np.abs(vt[~ok]) > 1e-6, axis=0) if np.any(~ok) else np.zeros(k, bool)
        stderr = [None if undetermined[i] else float(math.sqrt(max(c[i, i], 0.0))) for i in range(k)]
        cov = c.tolist()

    # identifiability, scale-free
    sc = scales(comps, ev.x)
    ref = max(float(np.max(np.abs(w * t))) for t, w in zip(targets, sqrtws)) or 1.0
    effect = np.max(np.abs(J), axis=0) * sc if J.size else np.zeros(k)
    weak = [i for i in range(k) if effect[i] < WEAK * ref]
    for path, members in _group(comps, weak):
        i = members[0]
        warnings.append(f"{path} is not identifiable from these targets: a change of {sc[i]:.3g} moves no pixel by "
                        f"more than {max(effect[j] for j in members) / ref:.1e} of the brightest target value; "
                        f"{hint(comps[i].base)}")
    _, sn, vtn = np.linalg.svd(J * sc, full_matrices=False)
    cond_scaled = _cond(sn)
    if k > 1 and (cond_scaled is None or cond_scaled > SINGULAR):
        weakest = vtn[-1] * np.sign(vtn[-1][np.argmax(np.abs(vtn[-1]))])
        order = [i for i in np.argsort(-np.abs(weakest)) if abs(weakest[i]) >= 0.3]
        if not set(order) <= set(weak):
            combo = " ".join(f"{'+' if weakest[i] >= 0 else '-'} {abs(weakest[i]):.2f}*{names[i]}" for i in order)
            what = "singular" if cond_scaled is None else f"near-singular (condition number {cond_scaled:.2e})"
            warnings.append(f"J^T J is {what} with each parameter scaled by its characteristic change: these "
                            f"targets do not determine the combination {combo[2:]}")
    for i, c in enumerate(comps):
        if i in weak:
            continue
        if stderr[i] is not None and stderr[i] > 5 * sc[i]:
            warnings.append(f"{c.name} is poorly determined: standard error {stderr[i]:.3g} against a value of "
                            f"{ev.x[i]:.4g}")
        con = c.constraint
        width = (con.hi - con.lo) if con.kind == INTERVAL else max(1.0, abs(con.lo))
        if ev.x[i] - con.lo < 2e-3 * width or (con.kind == INTERVAL and con.hi - ev.x[i] < 2e-3 * width):
            warnings.append(f"{c.name} = {ev.x[i]:.4g} ended at a bound of {con.describe()}; its standard error "
                            "there is not meaningful")
    return Uncertainty(stderr, cond, cond_scaled, cov, sigma, warnings)


def _group(comps: Sequence[Component], members: Sequence[int]):
    """Indices grouped by the user's path; a path whose components are all listed is named as a whole."""
    out: dict[str, list[int]] = {}
    for i in members:
        out.setdefault(comps[i].path, []).append(i)
    for path, idx in out.items():
        whole = len(idx) == sum(c.path == path for c in comps)
        yield (path if whole else ", ".join(comps[i].name for i in idx)), idx


# ----------------------------------------------------------------------------- output files


def _json_safe(x):
    """NaN and infinities (not JSON) become null; NumPy scalars become Python numbers."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def write_json(path: str, data: dict) -> None:
    data = _json_safe(data)

    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=2, allow_nan=False)
            f.write("\n")
    atomic_write(path, write)


def outputs(result_path: str, views: int) -> dict:
    """The files written next to RESULT.json: residual images (per view) and the convergence plot."""
    stem = os.path.splitext(result_path)[0]
    tag = (lambda i: "") if views == 1 else (lambda i: f"-{i}")
    return {"residual_exr": [f"{stem}.residual{tag(i)}.exr" for i in range(views)],
            "residual_png": [f"{stem}.residual{tag(i)}.png" for i in range(views)],
            "convergence_png": f"{stem}.convergence.png"}


def write_residual_images(exr_paths, png_paths, images) -> None:
    """Signed residuals ``sqrt(w) (render - target)`` as EXR; ``|residual|`` scaled to white at its maximum as PNG."""
    import jaxrt

    for exr, png, img in zip(exr_paths, png_paths, images):
        jaxrt.save_image(exr, img)  # atomic
        a = np.abs(img)
        top = float(a.max())
        jaxrt.save_image(png, a / top if top > 0 else a)


def plot_convergence(path: str, result, title: str = "") -> None:
    """Loss and gradient norm per step, a PNG written atomically (matplotlib's object API: no
    pyplot, no global figure state)."""
    from matplotlib.figure import Figure

    loss = np.asarray(result.loss_history, np.float64)
    grad = np.asarray(result.grad_norm_history, np.float64)
    fig = Figure(figsize=(6.4, 4.0), dpi=100)
    ax = fig.subplots()
    steps = np.arange(len(loss))
    tiny = np.finfo(np.float64).tiny
    ax.semilogy(steps, np.maximum(loss, tiny), "o-", ms=3, color="C0", label="loss 0.5 sum r^2")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss (0.5 x sum of squared residuals)")
    ax2 = ax.twinx()
    ax2.semilogy(steps, np.maximum(grad, tiny), "s--", ms=3, color="C1", label="gradient norm")
    ax2.set_ylabel("gradient norm (solver variables)")
    lines = ax.get_lines() + ax2.get_lines()
    ax.legend(lines, [ln.get_label() for ln in lines], loc="upper right")
    ax.set_title(title or f"{result.solver}: {result.result.split(':')[0]} after {result.steps} steps")
    ax.grid(True, which="both", alpha=0.3)
    fig.subplots_adjust(left=0.13, right=0.86, bottom=0.12, top=0.92)  # fixed: tight_layout costs 0.2 s

    def write(tmp):
        fig.savefig(tmp, format="png")

    atomic_write(path, write)


def table(result, truth: Optional[dict] = None) -> str:
    """A Markdown table: (true /) initial / recovered / standard error per parameter path."""
    def fmt(v):
        if v is None:
            return "n/a"
        if isinstance(v, list):
            return "[" + ", ".join(fmt(a) for a in v) + "]"
        if isinstance(v, np.ndarray) and v.ndim == 3:  # a texture's standard errors
            ok = v[np.isfinite(v)]
            return f"median {np.median(ok):.3g}, max {ok.max():.3g}" if ok.size else "n/a"
        return f"{v:.6g}"

    def fmt_value(v):
        if isinstance(v, np.ndarray) and v.ndim == 3:  # a texture
            mean = ", ".join(f"{m:.3g}" for m in v.reshape(-1, 3).mean(0))
            return f"{v.shape[0]}x{v.shape[1]} texture, mean [{mean}]"
        return fmt(v)

    head = ["parameter"] + (["true"] if truth is not None else []) + ["initial", "recovered", "std. error"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for path in result.recovered:
        cells = [path] + ([fmt_value(truth.get(path))] if truth is not None else [])
        cells += [fmt_value(result.initial[path]), fmt_value(result.recovered[path]), fmt(result.stderr[path])]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def write_outputs(path: str, result, extra: Optional[dict] = None) -> list[str]:
    """RESULT.json (with ``extra`` keys), the residual images and the convergence plot, each atomically.

    A fitted texture is written beside RESULT.json as ``<stem>.<path>.exr`` (H x W x 3, rows from
    the top), its texels no view sees as ``<stem>.<path>.unseen.png`` (white: unseen); in the
    JSON, ``recovered[path]`` is that EXR's file name relative to RESULT.json, ``initial[path]``
    the start's mean colour, and ``textures[path]`` says the shape, the files and the unseen count.
    Per-texel standard errors, where the fit computed them, go to ``<stem>.<path>.stderr.exr``
    (NaN where a texel is undetermined) and ``stderr[path]`` names that file."""
    import jaxrt

    files = outputs(path, len(result.residual_images))
    data = result.to_dict()
    data.update(extra or {})
    data["files"] = files
    written = []
    stem = os.path.splitext(path)[0]
    folder = os.path.dirname(os.path.abspath(path))
    textures = {}
    rel = lambda f: os.path.relpath(os.path.abspath(f), folder)
    for key, value in result.recovered.items():
        if not (isinstance(value, np.ndarray) and value.ndim == 3):
            continue
        exr, mask = f"{stem}.{key}.exr", f"{stem}.{key}.unseen.png"
        jaxrt.save_image(exr, value)
        unseen = np.asarray(result.unseen.get(key, np.zeros(value.shape[:2], bool)))
        jaxrt.save_image(mask, np.repeat(unseen[..., None].astype(np.float64), 3, axis=2))
        written += [exr, mask]
        data["recovered"] = {**data["recovered"], key: rel(exr)}
        data["initial"] = {**data["initial"], key: np.asarray(result.initial[key]).reshape(-1, 3).mean(0).tolist()}
        textures[key] = {"shape": list(value.shape), "file": rel(exr), "unseen_mask": rel(mask),
                         "unseen_texels": int(unseen.sum())}
        err = result.stderr.get(key)
        if isinstance(err, np.ndarray):  # per texel, NaN where undetermined (unseen, at a bound)
            sef = f"{stem}.{key}.stderr.exr"
            jaxrt.save_image(sef, err)
            written.append(sef)
            data["stderr"] = {**data["stderr"], key: rel(sef)}
            textures[key]["stderr"] = rel(sef)
    if textures:
        data["textures"] = textures
    if result.residual_images:
        write_residual_images(files["residual_exr"], files["residual_png"], result.residual_images)
    plot_convergence(files["convergence_png"], result)
    write_json(path, data)
    return [path] + files["residual_exr"] + files["residual_png"] + [files["convergence_png"]] + written
