"""rig.toml, the one schema: errors name the file, the table and the key (with the value found); files written
before tomli-w still load to the same rig; the written file loads back equal."""

from __future__ import annotations

from pathlib import Path

import pytest

from fusion.errors import RigInputError
from services.rigfile import RigFileSchema, dump_rig, load_rig, rig_to_dict

DATA = Path(__file__).parent / "data"


@pytest.mark.parametrize(("text", "needles"), [
    ("[imu]\nrate_hz = 0.5\n", ["[imu] rate_hz:", ">= 1.0", "got 0.5"]),
    ("[imu]\nlever_arm_b_m = [0.0, 0.0, 30.0]\n", ["[imu] lever_arm_b_m[2]:", "<= 10.0", "got 30.0"]),
    ("[imu]\nlever_arm_b_m = [0.0, 0.0]\n", ["[imu] lever_arm_b_m:", "length 3"]),
    ("[imu]\nseed = -1\n", ["[imu] seed:", ">= 0"]),
    ("[imu]\npreset = \"nope\"\n", ["[imu]:", "unknown IMU preset 'nope'"]),
    ("[run]\nimages = 1\n", ["[run] images:", "`bool`"]),
    ("[run]\nwidth = 4\n", ["[run] width:", ">= 8", "got 4"]),
    ("[run]\nfps = 4\n", ["[run]: unknown key(s) fps", "camera_rate_hz"]),
    ("[model]\nkind = \"cube\"\n", ["[model] kind:", "'default'"]),
    ("[services]\nrestart_backoff_s = 0\n", ["[services] restart_backoff_s:", "> 0.0"]),
    ("[services]\nrecorder = {}\n", ["[services]: unknown key(s) recorder", "fusion"]),
    ("[services]\nsim = 3\n", ["[services] sim:", "`object`"]),
    ("[cameras.top]\nname = \"top\"\n", ["[cameras]: missing table [cameras.side]"]),
    ("[camera]\nx = 1\n", [": unknown table(s)/key(s) camera", "cameras"]),
    ("name = \"x\"\n", [": unknown table(s)/key(s) name"]),
])
def test_errors_name_the_file_table_key_and_value(tmp_path: Path, text: str, needles: list[str]) -> None:
    f = tmp_path / "rig.toml"
    f.write_text(text)
    with pytest.raises(RigInputError) as err:
        load_rig(f)
    msg = str(err.value)
    assert msg.startswith((f"{f} ", f"{f}:")), msg
    assert "\n" not in msg
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_the_schema_lists_every_table() -> None:
    assert set(RigFileSchema.__struct_fields__) == {
        "rig", "scenario", "imu", "cameras", "model", "render", "run", "reference", "zenoh", "services",
    }


def test_a_file_of_the_hand_written_emitter_still_loads_and_round_trips(tmp_path: Path) -> None:
    old = load_rig(DATA / "rig_written_by_hand_emitter.toml")
    assert (old.imu.preset, old.imu.rate_hz, old.imu.lever_arm_b_m) == ("adis16448", 1000.0, (0.1, -0.02, 0.03))
    assert old.imu.faults == ({"kind": "bias-step", "t_s": 1.0, "sensor": "gyro", "axis": 1, "step": 0.01},)
    assert (old.run.width, old.run.height, old.run.seed, old.run.duration_s) == (640, 512, 2, 3.0)
    assert old.scenario is not None and old.scenario.to_dict()["name"] == "heave"
    dump_rig(old, tmp_path / "rig.toml")
    new = load_rig(tmp_path / "rig.toml")
    assert rig_to_dict(new, tmp_path) == rig_to_dict(old, tmp_path)


def test_no_file_gives_the_defaults() -> None:
    cfg = load_rig(None)
    assert (cfg.name, cfg.scenario, cfg.path, dict(cfg.services)) == ("demo", None, None, {})
    assert cfg.where == "<defaults>" and cfg.run_dir is None and cfg.service_table("sim") == {}


def test_given_tables_tell_the_fusion_service_whether_to_tune_for_the_imu_preset(tmp_path: Path) -> None:
    from services.nodes.fusion import FusionServiceSettings, filter_settings_for

    f = tmp_path / "rig.toml"
    f.write_text('[rig]\nname = "x"\n')
    assert load_rig(f).given_tables == {"rig"}
    f.write_text('[imu]\npreset = "adis16448"\nrate_hz = 1000.0\n')
    cfg = load_rig(f)
    assert cfg.given_tables == {"imu"}
    settings = FusionServiceSettings()
    untuned = filter_settings_for(settings, None).to_dict()
    tuned = filter_settings_for(settings, cfg.imu).to_dict()
    assert untuned != tuned
    assert tuned == filter_settings_for(FusionServiceSettings(imu_preset="adis16448"), None).to_dict()
