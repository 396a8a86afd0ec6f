"""``fitting fit SCENE... --target T... --params P,... -o RESULT.json`` and ``fitting demo``.

Bad input (unknown path, target of the wrong size, NaN pixels, unreadable files, ...) prints one
line ``fitting: error: ...`` and exits with status 2; warnings are ``fitting: warning: ...``
lines. Ctrl-C during the iterations writes the best result so far and exits with status 130.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from ._fit import SOLVERS

_FIT_HELP = """\
Recover material parameters from target images.

Views: give one SCENE for all targets (the same camera and lights, e.g. several exposures), or
one SCENE per --target, in the same order (several views of the same materials: other cameras
or lights); all views are fitted jointly.

Writes RESULT.json (keys: recovered, stderr, initial, iterations, wall_time_s, loss_history,
solver, result, warnings, ...), the residual image sqrt(w)(render - target) next to it as
RESULT.residual.exr (signed) and RESULT.residual.png (|residual|, white at its maximum; with
several views RESULT.residual-0.exr, ...) and the convergence plot RESULT.convergence.png.

examples:
  fitting fit scene.json --target photo.exr --params plastic.rho,plastic.rho_s,plastic.p -o fit.json
  fitting fit front.json side.json --target front.exr --target side.exr \\
      --params glass.eta --init glass.eta=1.3 --bounds glass.eta=1:2 -o eta.json
"""


def _split(text: str) -> list[str]:
    """Split on commas outside brackets: ``a=1,b=[1,2,3]`` -> ``["a=1", "b=[1,2,3]"]``."""
    out, depth, cur = [], 0, ""
    for ch in text:
        depth += ch == "["
        depth -= ch == "]"
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    out.append(cur)
    return [s.strip() for s in out if s.strip()]


class UsageError(ValueError):
    pass


def _assignments(items, what: str) -> dict[str, str]:
    out = {}
    for item in items or []:
        for part in _split(item):
            if "=" not in part:
                raise UsageError(f"--{what} {part!r}: expected PATH=VALUE")
            key, value = part.split("=", 1)
            out[key.strip()] = value.strip()
    return out


def _number_or_list(key: str, text: str, what: str):
    try:
        v = json.loads(text)
    except json.JSONDecodeError:
        raise UsageError(f"--{what} {key}={text}: expected a number or [r, g, b]") from None
    ok = isinstance(v, (int, float)) and not isinstance(v, bool)
    ok = ok or (isinstance(v, list) and len(v) == 3 and all(isinstance(a, (int, float)) for a in v))
    if not ok:
        raise UsageError(f"--{what} {key}={text}: expected a number or [r, g, b]")
    return v


def _bound(key: str, text: str):
    lo, sep, hi = text.partition(":")
    if not sep:
        raise UsageError(f"--bounds {key}={text}: expected LO:HI (either may be empty for the default / none)")
    try:
        return (float(lo) if lo.strip() else None, float(hi) if hi.strip() else None)
    except ValueError:
        raise UsageError(f"--bounds {key}={text}: LO and HI must be numbers") from None


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fitting", description="Fit material parameters of jaxrt scenes to images.")
    sub = p.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fit", help="recover parameters from target images", description=_FIT_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    f.add_argument("scene", nargs="+", metavar="SCENE",
                   help="scene file(s): one for all targets, or one per --target ('default': the bundled scene)")
    f.add_argument("--target", action="append", required=True, metavar="T.exr",
                   help="target image, linear .exr (a .png is accepted with a warning); repeat for several views")
    f.add_argument("--params", action="append", required=True, metavar="P,P,...",
                   help="parameter paths to fit, comma-separated (plastic.rho, glass.eta, floor.rho[0], ...)")
    f.add_argument("--solver", default="auto", choices=SOLVERS,
                   help="auto (default): bracket for one scalar unknown, else lm (matrix-free where a texture is "
                        "fitted; lbfgs also fits textures)")
    f.add_argument("--init", action="append", metavar="P=V,...",
                   help="start values, e.g. glass.eta=1.3,plastic.rho=[0.5,0.2,0.1] (default: the scene's)")
    f.add_argument("--bounds", action="append", metavar="P=LO:HI,...",
                   help="constraint bounds, e.g. glass.eta=1:2.5 (HI empty: no upper bound)")
    f.add_argument("--mask", action="store_true", help="mask out NaN/inf target pixels instead of failing")
    f.add_argument("--prior", metavar="KIND=W",
                   help="for textures: tv=W (total variation) or smooth=W (squared differences of neighbouring texels)")
    f.add_argument("--max-steps", type=int, default=100, help="most solver steps (default 100)")
    f.add_argument("--spp", type=int, help="samples per pixel (overrides the scene)")
    f.add_argument("--max-depth", type=int, help="reflection/refraction bounces (overrides the scene)")
    f.add_argument("--noise-sigma", type=float, help="known noise std of the target (default: estimated)")
    f.add_argument("--rtol", type=float, help="relative tolerance of the termination test")
    f.add_argument("--atol", type=float, help="absolute tolerance of the termination test")
    f.add_argument("--learning-rate", type=float, default=0.05, help="Adam's learning rate (default 0.05)")
    f.add_argument("--edge-grad", default="auto", choices=("auto", "ad"),
                   help="derivative in eta: auto (default) differentiates the antialiased pixel for a refracting "
                        "material's eta, so edges seen through glass move; ad: plain AD of the point samples")
    f.add_argument("--x32", action="store_true", help="compute in float32 (default float64)")
    f.add_argument("-q", "--quiet", action="store_true", help="no per-iteration lines")
    f.add_argument("--profile", action="store_true",
                   help="print where the time went (load, compile per program, steps); always in RESULT.json's timing")
    f.add_argument("-o", "--output", required=True, metavar="RESULT.json", help="result file (.json)")
    d = sub.add_parser("demo", help="render the bundled scene and recover its plastic and glass",
                       description="Render jaxrt's bundled scene with known materials, then recover plastic.rho, "
                                   "plastic.rho_s, plastic.p and glass.eta from a wrong start.")
    d.add_argument("--out", metavar="DIR", help="also write the target, RESULT.json, residual and plot here")
    d.add_argument("--width", type=int, default=160)
    d.add_argument("--height", type=int, default=120)
    d.add_argument("--spp", type=int, default=4,
                   help="samples per pixel (default 4, stratified: eta is differentiated as the antialiased pixel)")
    d.add_argument("--solver", default="auto", choices=SOLVERS,
                   help="auto (default): bracket for one scalar unknown, else lm")
    d.add_argument("--max-steps", type=int, default=50)
    d.add_argument("-q", "--quiet", action="store_true")
    return p


def _fail(message: str, code: int = 2) -> int:
    print(f"fitting: error: {message}", file=sys.stderr)
    return code


def _warn(message: str) -> None:
    print(f"fitting: warning: {message}", file=sys.stderr)


def print_iteration(it) -> None:
    print(f"step {it.step:4d}  loss {it.loss:.6e}  |grad| {it.grad_norm:.3e}  step {it.step_size:.3e}  "
          f"{it.elapsed:8.2f} s", flush=True)


def print_profile(timing: dict) -> None:
    """``--profile``: RESULT.json's ``timing`` as a few lines."""
    proc = timing.get("process", {})
    print(f"profile: load {timing.get('load_s', 0):.2f} s, first calls (compile or cache load) "
          f"{timing.get('first_call_s', 0):.2f} s, {timing.get('steps', 0)} steps: render+Jacobian "
          f"{timing.get('render_s', 0):.2f} s ({timing.get('per_step_render_s', 0):.3f} s a call, "
          f"{timing.get('pixel_calls', 0)} with the pixel derivative), solver {timing.get('solver_s', 0):.2f} s")
    print(f"profile: XLA compiles {proc.get('xla_compiles', 0)}, persistent-cache hits {proc.get('cache_hits', 0)}, "
          f"trace {proc.get('trace_s', 0):.2f} s, lower {proc.get('lower_s', 0):.2f} s, "
          f"compile or load {proc.get('compile_s', 0):.2f} s")
    for name, sec in sorted(timing.get("compile", {}).items(), key=lambda kv: -kv[1]):
        print(f"profile:   {name}: {sec:.2f} s")


def fit_command(args) -> int:
    import jax

    import jaxrt

    from ._fit import fit
    from ._params import FitError
    from ._report import table, write_outputs
    from .demo import default_scene_path

    out_dir = os.path.dirname(os.path.abspath(args.output))
    if not os.path.isdir(out_dir):
        return _fail(f"{args.output}: output folder {out_dir} does not exist")
    if os.path.splitext(args.output)[1].lower() != ".json":
        return _fail(f"{args.output}: the result file must end in .json")
    if len(args.scene) not in (1, len(args.target)):
        return _fail(f"{len(args.scene)} scenes for {len(args.target)} targets: give one scene for all targets "
                     "or one per --target")
    try:
        params = [p for item in args.params for p in _split(item)]
        init = {k: _number_or_list(k, v, "init") for k, v in _assignments(args.init, "init").items()}
        bounds = {k: _bound(k, v) for k, v in _assignments(args.bounds, "bounds").items()}
        paths = [default_scene_path() if s == "default" else s for s in args.scene]
        t_load = time.perf_counter()
        scenes = [jaxrt.load_scene(p) for p in paths]
        load_s = time.perf_counter() - t_load
    except (UsageError, jaxrt.SceneError) as e:
        return _fail(str(e))
    try:
        result = fit(scenes, list(args.target), params, solver=args.solver, init=init or None,
                     mask=True if args.mask else None, max_steps=args.max_steps, rtol=args.rtol, atol=args.atol,
                     spp=args.spp, max_depth=args.max_depth, noise_sigma=args.noise_sigma,
                     callback=None if args.quiet else print_iteration, bounds=bounds or None,
                     learning_rate=args.learning_rate, edge_grad=args.edge_grad, prior=args.prior)
    except FitError as e:
        return _fail(str(e))
    result.timing["load_s"] = load_s
    counter = getattr(args, "counter", None)  # main's
    result.timing["process"] = counter.as_dict() if counter is not None else {}  # everything this process compiled or loaded so far
    result.timing["cache_dir"] = jax.config.jax_compilation_cache_dir or None
    if args.profile:
        print_profile(result.timing)
    print(table(result))
    print(f"{result.solver}: {result.result.split(':')[0]} after {result.steps} steps, loss {result.loss:.6e}, "
          f"{result.wall_time_s:.2f} s")
    for w in result.warnings:
        _warn(w)
    extra = {"scenes": paths, "targets": list(args.target), "params": params}
    try:
        written = write_outputs(args.output, result, extra)
        # the fitted scene's materials as MTL (every fit: the scene format's inverse illum table)
        mtl = jaxrt.write_mtl(os.path.splitext(args.output)[0] + ".mtl", scenes, result.recovered)
        written += [f for f in mtl if f not in written]
    except OSError as e:
        return _fail(f"cannot write the results: {e}")
    print("wrote " + ", ".join(written))
    return 130 if result.result == "interrupted" else 0


def demo_command(args) -> int:
    from .demo import run_demo

    if args.out and not os.path.isdir(args.out):
        try:
            os.makedirs(args.out, exist_ok=True)
        except OSError as e:
            return _fail(f"--out {args.out}: {e}")
    result = run_demo(out=args.out, width=args.width, height=args.height, spp=args.spp, solver=args.solver,
                      max_steps=args.max_steps, callback=None if args.quiet else print_iteration)
    return 130 if result.result == "interrupted" else 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    import jax

    import jaxrt

    jaxrt.enable_cache()  # compiled programs persist between runs (JAXRT_NO_CACHE=1: off)

    x64 = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", not getattr(args, "x32", False))
    t0 = time.perf_counter()
    from jaxrt import CompileCounter

    try:
        with CompileCounter() as args.counter:
            if args.command == "fit":
                return fit_command(args)
            return demo_command(args)
    except KeyboardInterrupt:
        return _fail(f"interrupted after {time.perf_counter() - t0:.1f} s, before any result", 130)
    except ValueError as e:  # remaining bad input (e.g. a bad --spp for the scene's sampler)
        return _fail(str(e))
    except Exception as e:  # never a traceback for the user; FITTING_DEBUG=1 shows it
        if os.environ.get("FITTING_DEBUG"):
            raise
        return _fail(f"unexpected {type(e).__name__}: {e} (please report this; FITTING_DEBUG=1 shows the traceback)",
                     1)
    finally:
        jax.config.update("jax_enable_x64", x64)


if __name__ == "__main__":
    sys.exit(main())
