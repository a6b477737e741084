"""Machine files: the reference loads, files of the same schema load, bad files fail clearly."""

import hashlib
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from workbench.errors import MachineFileError
from workbench.machine import REFERENCE_MACHINE, load_machine, parse_machine

from conftest import FIXTURES

SHARED_COPY = Path(__file__).resolve().parents[2] / "shared" / "data" / "reference_machine.toml"


def test_reference_machine_values(spec):
    assert spec.name == "reference-desktop-cnc-v2"
    # version 2: the structural modes of the seed's regime (x at 12 Hz, zero 20 Hz; y at 30 / 38 Hz)
    assert (spec.axes["x"].mode_pole_hz, spec.axes["x"].mode_zero_hz) == (12.0, 20.0)
    assert (spec.axes["y"].mode_pole_hz, spec.axes["y"].mode_zero_hz) == (30.0, 38.0)
    assert spec.ts == 0.002
    assert list(spec.axes) == ["x", "y"]
    # seed Eq. 16
    assert spec.axes["x"].nominal_num == (0.487, -0.8471, 0.7827, -0.3768)
    assert spec.axes["y"].nominal_den == (1.0, -0.1282, 0.0217, -0.001, 0.0001)
    assert spec.cutting.phase_rad == {"x": (0.0, 0.7), "y": (1.1, 2.0)}
    assert spec.cutting.harmonics == (1.0, 2.0)
    assert spec.accelerometer.clock_drift_ppm == 20.0
    assert spec.sha256 == hashlib.sha256(REFERENCE_MACHINE.read_bytes()).hexdigest()


@pytest.mark.skipif(not SHARED_COPY.exists(), reason="shared/ not beside the repository")
def test_dataset_copy_is_the_shared_file():
    assert REFERENCE_MACHINE.read_bytes() == SHARED_COPY.read_bytes()


def test_nominal_tf_is_eq16(spec):
    tf = spec.nominal_tf("x")
    assert tf.dt == 0.002
    assert list(tf.num[0][0]) == pytest.approx([0.487, -0.8471, 0.7827, -0.3768])


def test_other_file_of_the_same_schema_loads(tmp_path):
    data = tomllib.loads(REFERENCE_MACHINE.read_text())
    data["name"] = "other"
    data["control_period_s"] = 0.001
    data["axis"]["x"]["mode_pole_hz"] = 55.0
    data["axis"]["y"]["lag_tau_s"] = 0.0  # no lag
    data["accelerometer"]["sample_rate_hz"] = 4000.0
    data["frf_test"]["f_stop_hz"] = 400.0
    spec = parse_machine(data, label="other.toml")
    assert spec.axes["x"].mode_pole_hz == 55.0 and spec.ts == 0.001


def test_single_axis_machine_loads():
    data = tomllib.loads(REFERENCE_MACHINE.read_text())
    del data["axis"]["y"]
    del data["cutting"]["phase_y_rad"]
    assert list(parse_machine(data).axes) == ["x"]


BAD_FILES = {
    "missing_key.toml": "missing_key.toml: axis.y.lag_tau_s: missing key (expected a number)",
    "negative_rate.toml": "negative_rate.toml: accelerometer.sample_rate_hz: expected a number > 0, found -2000.0",
    "non_numeric_coefficient.toml": "non_numeric_coefficient.toml: axis.x.nominal_num[2]: expected a number, found 'abc'",
    "unknown_key.toml": "unknown_key.toml: axis.x.mode_pole_hzz: unknown key (did you mean 'mode_pole_hz'?)",
    "unstable.toml": "unstable.toml: axis.x.nominal_den: the model must be stable: pole at z = ",
    "not_toml.toml": "not_toml.toml: not valid TOML: ",
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_machine_file_error(name):
    with pytest.raises(MachineFileError) as info:
        load_machine(FIXTURES / "machines" / name)
    msg = str(info.value)
    assert msg.startswith(BAD_FILES[name])
    assert "\n" not in msg


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda d: d["axis"]["x"].update(nominal_num=[0.1, 0.487, -0.8471, 0.7827, -0.3768]), "axis.x.nominal_num: the model must be strictly proper"),
        (lambda d: d["axis"]["x"].update(nominal_den=[1.0, 0.5]) or d["axis"]["x"].update(nominal_num=[0.5]), "axis.x.nominal_den: pole at z = -0.5 on the negative real axis"),
        (lambda d: d["cutting"].update(phase_x_rad=[0.0]), "cutting.phase_x_rad: expected 2 values (one per harmonic), found 1"),
        (lambda d: d["cutting"].update(flutes=2.5), "cutting.flutes: expected an integer > 0, found 2.5"),
        (lambda d: d["encoder"].update(resolution_mm=True), "encoder.resolution_mm: expected a number > 0, found boolean true"),
        (lambda d: d["frf_test"].update(f_stop_hz=300.0), "frf_test.f_stop_hz: expected a number below the controller's Nyquist frequency 250 Hz"),
        (lambda d: d.pop("encoder"), "encoder: missing table"),
        (lambda d: d["axis"]["x"].update(lag_tau_s=-0.003), "axis.x.lag_tau_s: expected a number >= 0, found -0.003"),
        (lambda d: d.update(control_period_s="2 ms"), "control_period_s: expected a number > 0, found '2 ms'"),
    ],
)
def test_schema_errors(edit, expected):
    data = tomllib.loads(REFERENCE_MACHINE.read_text())
    edit(data)
    with pytest.raises(MachineFileError, match="^bad.toml: " + expected.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
        parse_machine(data, label="bad.toml")


def test_missing_file(tmp_path):
    with pytest.raises(MachineFileError, match="machine file not found"):
        load_machine(tmp_path / "nope.toml")


@pytest.mark.parametrize("name", ["missing_key.toml", "negative_rate.toml", "non_numeric_coefficient.toml"])
def test_cli_bad_machine_exit_2(name):
    path = FIXTURES / "machines" / name
    before = path.read_bytes()
    for argv in (["machine", "check", str(path)], ["simulate", "frf", "--machine", str(path), "--duration-s", "1"]):
        proc = subprocess.run([sys.executable, "-m", "workbench", *argv], capture_output=True, text=True)
        assert proc.returncode == 2
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0] == "error: " + BAD_FILES[name]
        assert proc.stdout == "" or "machine" in proc.stdout
    assert path.read_bytes() == before  # the input is never modified


def test_the_changed_machines_are_what_their_generator_writes_and_change_one_part_each():
    """Issue 37: datasets/machines/changed/ (python -m workbench.machine.variants): the reference
    machine file with one part changed, loadable, the change as named and nothing else."""
    from pathlib import Path

    from workbench.machine import load_machine
    from workbench.machine.variants import CHANGES, OUT_DIR, variant_text

    ref = load_machine()
    assert sorted(p.stem for p in Path(OUT_DIR).glob("*.toml")) == sorted(CHANGES)
    for name in CHANGES:
        assert (OUT_DIR / f"{name}.toml").read_text() == variant_text(name), name
    got = {name: load_machine(OUT_DIR / f"{name}.toml") for name in CHANGES}
    assert got["payload_x"].axes["x"].mode_pole_hz == pytest.approx(0.85 * ref.axes["x"].mode_pole_hz)
    assert got["payload_x"].axes["x"].mode_zero_hz == pytest.approx(0.85 * ref.axes["x"].mode_zero_hz) and got["payload_x"].axes["y"] == ref.axes["y"]
    assert all(got["friction_x2"].axes[a].coulomb_mm == pytest.approx(2 * ref.axes[a].coulomb_mm) for a in "xy")
    assert got["cutting_x1_5"].cutting.spindle_rpm == 9000 and got["cutting_x1_5"].cutting.amplitude_mm_at_30mm_s == pytest.approx([1.5 * v for v in ref.cutting.amplitude_mm_at_30mm_s])
    assert all(got["lag_x1_3"].axes[a].lag_tau_s == pytest.approx(1.3 * ref.axes[a].lag_tau_s) for a in "xy")
    for name, spec in got.items():  # the rest as it was
        assert spec.ts == ref.ts and spec.accelerometer == ref.accelerometer and spec.encoder == ref.encoder, name
