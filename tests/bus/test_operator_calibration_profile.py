"""`harvest calibrate hand-eye --twin --profile NAME|FILE`: the self-test calibrates under a twin
error profile's arm error (the model ``harvest bench --profile`` uses), so a user sees what the
field arm does to a calibration before meeting it on the real cell."""

from __future__ import annotations

import json

from services.cli import main as harvest
from services.operator.calibration_file import load_calibration


def _calibrate(tmp_path, capsys, *extra: str) -> tuple[int, dict, str]:
    out = tmp_path / f"d415-{'-'.join(extra) or 'plain'}.yaml"
    rc = harvest(["calibrate", "hand-eye", "--eye-to-hand", "--twin", "--views", "12", "--seed", "4",
                  "-o", str(out), *extra])
    captured = capsys.readouterr()
    report = json.loads(captured.out.strip().splitlines()[-1]) if rc == 0 else {}
    return rc, report, captured.err


def test_the_field_profile_arm_error_makes_the_self_test_calibration_worse(tmp_path, capsys):
    rc, ideal, _ = _calibrate(tmp_path, capsys, "--profile", "ideal")
    assert rc == 0
    rc, field, _ = _calibrate(tmp_path, capsys, "--profile", "field")
    assert rc == 0
    # Same views and seed: only the arm's true flange differs (the field profile's per-motion offsets).
    assert field["error_vs_twin_mm"] > ideal["error_vs_twin_mm"]
    assert field["translation_rms_mm"] > ideal["translation_rms_mm"]
    assert load_calibration(tmp_path / "d415---profile-field.yaml").source == "twin:field"


def test_an_unknown_profile_is_refused_with_its_name(tmp_path, capsys):
    rc, _, err = _calibrate(tmp_path, capsys, "--profile", "no-such-profile")
    assert rc == 2 and "no-such-profile" in err and "--profile" in err
