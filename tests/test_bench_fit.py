"""``jaxrt bench --sweep fit,mitsuba`` on the tiny scene of ``tests/test_bench.py``: fits with
cheaper settings, and Mitsuba 3 on the same scene. A file of its own, so that the two bench runs
(each a few minutes of compiling) go to the two test workers side by side."""

import contextlib
import io
import json

import pytest

from jaxrt_tools.cli import main
from test_bench import EXPECTED_SLOW, SCENE, md_rows

pytestmark = pytest.mark.slow  # five fits, each compiling its own programs, and Mitsuba (3 min)


@pytest.fixture(scope="module")
def slow_bench(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bench_slow")
    scene = tmp / "tiny.json"
    # what Mitsuba can express: no ambient term, no diffuse material that also reflects
    doc = dict(SCENE, ambient=0.0, materials=dict(SCENE["materials"], floor={"rho": 0.5}))
    scene.write_text(json.dumps(doc))
    out = tmp / "out"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["bench", str(scene), "--out", str(out), "--sweep", "fit,mitsuba", "--spps", "4",
                     "--ref-spp", "64", "--ref-depth", "6", "--repeats", "1"])
    return code, buf.getvalue(), out



def test_bench_fits_with_cheaper_settings_and_runs_mitsuba(slow_bench):
    """The fit knob recovers the floor's rho and the glass's eta from the reference with each
    cheaper setting and reports how far off they are; the mitsuba knob renders the same scene with
    Mitsuba 3 and measures its error against the same reference."""
    from jaxrt_tools import mitsuba

    code, stdout, out = slow_bench
    assert code == 0
    md = md_rows(out / "bench.md")
    want = [r for r in EXPECTED_SLOW if r[0] != "mitsuba" or mitsuba.available("llvm_ad_rgb")]
    assert [(r[0], r[1]) for r in md] == want
    fits = {r[1]: r for r in md if r[0] == "fit"}
    for name, r in fits.items():
        assert r[6] is not None and 0 <= r[6] < 10, (name, r)  # a fit that ran
        assert r[3] > 0
    # depth 1 misses light the reference has (the mirror and glass paths): its fit is worse than
    # that at the scene's own depth
    assert fits["max_depth 1"][6] > fits["max_depth 4"][6]
    for r in md:
        if r[0] == "mitsuba":
            assert r[6] is None and 0 < r[4] < 0.5 and r[3] > 0
