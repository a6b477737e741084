"""The workbench command: fast help, working commands, one-line errors with exit status 2."""

import subprocess
import sys

import workbench


def run_cli(*argv):
    return subprocess.run([sys.executable, "-m", "workbench", *argv], capture_output=True, text=True)


def test_help_imports_nothing_heavy():
    code = (
        "import sys\n"
        "from workbench import cli\n"
        "try:\n    cli.main(['--help'])\nexcept SystemExit:\n    pass\n"
        "heavy = [m for m in ('numpy', 'scipy', 'control', 'pandas', 'cvxpy', 'rerun') if m in sys.modules]\n"
        "print('HEAVY', heavy)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert "HEAVY []" in proc.stdout


def test_version():
    proc = run_cli("--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"workbench {workbench.__version__}"


def test_help_lists_only_working_commands():
    proc = run_cli("--help")
    assert proc.returncode == 0
    assert "machine" in proc.stdout and "simulate" in proc.stdout


def test_machine_check_reference():
    proc = run_cli("machine", "check")
    assert proc.returncode == 0, proc.stderr
    assert "valid machine file 'reference-desktop-cnc-v2'" in proc.stdout
    assert "74.7 Hz (zeta 0.218)" in proc.stdout  # x's resonant pair, Eq. 16 made continuous


def test_simulate_frf_summary():
    proc = run_cli("simulate", "frf", "--duration-s", "2", "--seed", "3")
    assert proc.returncode == 0, proc.stderr
    assert "axis x: 2 s simulated" in proc.stdout and "axis y: 2 s simulated" in proc.stdout
    assert "true rate 2000.0400 Hz" in proc.stdout  # the 20 ppm drift


def test_simulate_frf_nominal_only_one_axis():
    proc = run_cli("simulate", "frf", "--duration-s", "1", "--axis", "y", "--nominal-only")
    assert proc.returncode == 0, proc.stderr
    assert "parts on: none (nominal only)" in proc.stdout and "axis x:" not in proc.stdout


def test_simulate_bad_options_exit_2():
    for argv, message in [
        (("simulate", "frf", "--without", "spindle"), "error: unknown machine part 'spindle'; known parts: mode, lag"),
        (("simulate", "frf", "--axis", "z", "--duration-s", "1"), "error: --axis z: not an axis of reference_machine.toml"),
        (("simulate", "frf", "--duration-s", "0"), "error: --duration-s 0: expected a test length in (0, 14400] s"),
    ]:
        proc = run_cli(*argv)
        assert proc.returncode == 2
        assert proc.stderr.strip().startswith(message) and len(proc.stderr.strip().splitlines()) == 1
