"""``jaxrt bench`` on a tiny scene (12x9, through ``jaxrt_tools.cli.main``): it runs, its table has a row
for every knob and setting, it writes ``bench.md``, ``bench.csv`` and ``pareto.png``, and the
errors shrink as spp and max_depth grow (the scene has a mirror, glass and a reflective floor, so
deeper recursion adds light)."""

import contextlib
import csv
import io
import json
import math

import pytest

from jaxrt_tools.cli import main

pytestmark = pytest.mark.slow  # the bench compiles every knob's programs, and a fit sweep (5 min)

SCENE = {
    "camera": {"eye": [0, 1, 4], "look_at": [0, 0.5, 0], "up": [0, 1, 0], "fov": 40, "width": 12, "height": 9},
    "render": {"spp": 1, "max_depth": 4},
    "background": [0.2, 0.3, 0.5],
    "ambient": 0.05,
    "materials": {
        "floor": {"rho": 0.5, "rho_r": 0.3},
        "mirror": {"rho_r": [0.9, 0.85, 0.8]},
        "glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5},
    },
    "shapes": [
        {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
        {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "mirror"},
        {"type": "sphere", "center": [0.6, 0.5, 0], "radius": 0.5, "material": "glass"},
        {"type": "quad", "corner": [-1.5, 0, -1], "edge1": [3, 0, 0], "edge2": [0, 1.5, 0], "material": "floor"},
    ],
    "lights": [{"type": "point", "position": [2, 4, 3], "power": 300}],
}
SPPS, DEPTHS = (1, 16), range(0, 3)  # each depth its own program (about 7 s to compile)
# every (knob, setting) row the bench must produce for these arguments
EXPECTED = (
    [("spp", "1 center")] + [("spp", f"16 {s}") for s in ("grid", "stratified", "random")]
    + [("max_depth", str(d)) for d in DEPTHS]
    + [("min_weight", f"{w} at max_depth 6") for w in ("0 (off)", "0.001", "0.01", "0.1")]
    + [("precision", "float32"), ("precision", "float64")]
    + [("fresnel", "exact"), ("fresnel", "schlick")]
    + [("branching", "tree (exact)")] + [("branching", f"wavefront capacity {c}") for c in ("2", "1", "0.5")]
    + [("branching", "sample")]
    + [("program", "specialized (scene's terms)"), ("program", "general (every term)")]
    + [("accel", r) for r in ("bvh", "embree", "brute")]
)
# the slower knobs, asked for by name: fits with cheaper settings, and Mitsuba on the same scene
EXPECTED_SLOW = (
    [("fit", "spp 4"), ("fit", "max_depth 1"), ("fit", "max_depth 4"),
     ("fit", "fresnel schlick"), ("fit", "float32")]
    + [("mitsuba", "llvm_ad_rgb spp 4")]
)


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """One run of ``jaxrt bench`` for the module: (exit code, stdout, output folder)."""
    tmp = tmp_path_factory.mktemp("bench")
    scene = tmp / "tiny.json"
    scene.write_text(json.dumps(SCENE))
    out = tmp / "out"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["bench", str(scene), "--out", str(out), "--spps", ",".join(map(str, SPPS)),
                     "--depths", f"{DEPTHS[0]}-{DEPTHS[-1]}", "--ref-spp", "64", "--ref-depth", "6", "--repeats", "1"])
    return code, buf.getvalue(), out


def md_rows(path):
    """``(knob, setting, compile, time, rmse, max error, parameter error or None)`` of each row of
    bench.md's table."""
    rows = []
    for line in path.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 7 and cells[0] not in ("knob", "---"):
            rows.append((cells[0], cells[1], *map(float, cells[2:6]), float(cells[6]) if cells[6] else None))
    return rows


def test_bench_writes_the_three_files(bench):
    code, stdout, out = bench
    assert code == 0
    for name in ("bench.md", "bench.csv", "pareto.png"):
        assert (out / name).is_file() and str(out / name) in stdout
    assert (out / "pareto.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "pareto.png").stat().st_size > 10_000  # a real plot, not an empty canvas
    assert "12x9" in stdout and "reference" in stdout


def test_bench_table_has_every_knob_and_setting(bench):
    _, _, out = bench
    md = md_rows(out / "bench.md")
    assert [(r[0], r[1]) for r in md] == EXPECTED
    with open(out / "bench.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [(r["knob"], r["setting"]) for r in table] == EXPECTED
    for m, c in zip(md, table):  # the two files carry the same numbers
        assert m[3] == pytest.approx(float(c["time_ms"]), rel=0.01, abs=0.06)
        assert m[4] == pytest.approx(float(c["rmse"]), rel=0.01)
        assert m[5] == pytest.approx(float(c["max_err"]), rel=0.01)
        assert float(c["time_ms"]) > 0 and float(c["compile_s"]) >= 0
        assert 0 <= float(c["rmse"]) <= float(c["max_err"]) and math.isfinite(float(c["max_err"]))


def test_bench_errors_shrink_with_spp_and_depth(bench):
    _, _, out = bench
    with open(out / "bench.csv", newline="") as f:
        rmse = {(r["knob"], r["setting"]): float(r["rmse"]) for r in csv.DictReader(f)}
    # more samples per pixel: closer to the (antialiased) reference
    assert rmse["spp", "16 stratified"] < rmse["spp", "1 center"]
    assert rmse["spp", "16 grid"] < rmse["spp", "1 center"]
    # deeper recursion: the mirror, the glass and the floor's reflection add the light the reference has
    assert rmse["max_depth", "2"] < rmse["max_depth", "1"] < rmse["max_depth", "0"]
    # adaptive depth: thresholds up to 0.01 cut light far below this spp-1 image's noise (their
    # RMSE within 2% of the render without one, either way: the cut interacts with the noise),
    # 0.1 cuts the floor's second bounces and the glass's reflections (measured: 1.5x the RMSE)
    mw = [rmse["min_weight", f"{w} at max_depth 6"] for w in ("0 (off)", "0.001", "0.01", "0.1")]
    assert all(abs(m - mw[0]) <= 0.02 * mw[0] for m in mw[1:3])
    assert mw[3] > 1.2 * mw[0]
    # float32 and float64 at the same samples differ by rounding only
    assert rmse["precision", "float32"] == pytest.approx(rmse["precision", "float64"], abs=1e-4)
    # the general program computes the same image as the specialized one
    assert rmse["program", "general (every term)"] == pytest.approx(rmse["program", "specialized (scene's terms)"],
                                                                     abs=1e-5)
