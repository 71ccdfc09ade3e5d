"""What the viewer shows, seen: a fresh lockstep recording opened in rerun's web viewer (headless
Chromium, loopback only) by mr_hil/recording/tools/rrd-screenshot. Skipped where Chromium is missing
(CI need not install it). Slow on a CPU rasterizer: about a minute."""

import numpy as np
import pytest

from mr_hil.recording import screenshots

pytestmark = pytest.mark.skipif(screenshots.chromium() is None,
                                reason="needs Chromium for rrd-screenshot (Debian: apt-get install chromium "
                                       "libegl-mesa0 libgl1-mesa-dri fonts-dejavu-core)")

VIEWS = ["Car over the road", "Body: heave [m], pitch and roll [rad]", "Suspension deflection [m]", "Plant", "ECU",
         "FL damper [V]", "FR damper [V]", "RL damper [V]", "RR damper [V]", "Loop timing [µs]"]


def test_the_viewer_opens_a_fresh_lockstep_recording_as_the_blueprint_says(tmp_path):
    from PIL import Image

    rrd = screenshots.record("bump2", tmp_path, duration_s=1.0)
    png = tmp_path / "bump2.png"
    report = screenshots.screenshot(rrd, png, 0.6, size="1200x800")
    for name in VIEWS:
        assert f"'{name}'" in report, report
    # one camera, the blueprint's, in the car's frame (no tracking to re-frame it)
    eye = next(line for line in report.splitlines() if "3D eye" in line)
    assert "as the blueprint says" in eye and "tracking" not in eye, eye
    picture = np.asarray(Image.open(png).convert("RGB"), dtype=int)
    assert picture.shape[:2] == (800, 1200)
    car = picture[40:330, :590]  # the 3D view, top left
    # the bump on the road (orange), and the dampers near 2.5 V at the bump (yellow, the voltage ramp's end)
    orange = (car[..., 0] > 200) & (100 < car[..., 1]) & (car[..., 1] < 160) & (car[..., 2] < 80)
    yellow = (car[..., 0] > 200) & (car[..., 1] > 200) & (car[..., 2] < 90)
    assert orange.sum() > 100 and yellow.sum() > 30, (orange.sum(), yellow.sum())
