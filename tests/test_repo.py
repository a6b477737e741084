"""Repository conventions: CI runs the README's test command; the module map is complete."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def readme_commands():
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```\n(python3 -m venv .*?)\n```", text)


def test_readme_has_the_two_set_up_commands():
    commands = readme_commands()
    assert len(commands) == 2
    assert "workbench run pipelines/paper.toml" in commands[0]
    assert "pytest" in commands[1]


def test_ci_runs_exactly_the_readme_test_command():
    test_command = readme_commands()[1]
    ci_lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert test_command in ci_lines


def test_module_map_lists_every_module():
    doc = (ROOT / "docs" / "develop.md").read_text()
    for path in sorted((ROOT / "workbench").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if path.name in ("__main__.py",) or (path.name == "__init__.py" and path.parent.name != "workbench"):
            continue
        assert f"`{rel}`" in doc, f"docs/develop.md does not list {rel}"


def test_top_level_folders_exist():
    for name in ("workbench", "datasets", "pipelines", "tests", "reports", "benchmarks", "docs"):
        assert (ROOT / name).is_dir()


def test_the_readme_results_are_the_committed_reports():
    """The README's results block is what ``python -m workbench.report.readme`` writes from the
    committed report's metrics.json: they cannot drift apart."""
    from workbench.report.readme import committed_block, readme_block

    assert readme_block((ROOT / "README.md").read_text()) == committed_block().strip(), (
        "README.md's results block differs from reports/committed/paper/metrics.json: run `python -m workbench.report.readme`"
    )


def test_the_seed_figures_have_one_home():
    """The seed's numbers are code only in ``workbench/seed.py``: no numeric literal with their
    values anywhere else in the package (words in docstrings and comments may quote them)."""
    import io
    import tokenize

    from workbench import seed

    values = {seed.SEC31_IM_REDUCTION_PCT, seed.SEC33_COMPUTE_S_MACHINING, *seed.SEC33_DT_FASTER_PCT.values(), *seed.SEC33_TWIN_REDUCTION_PCT.values()} - {4.0}
    found = []
    for path in sorted((ROOT / "workbench").rglob("*.py")):
        if path.name == "seed.py":
            continue
        for tok in tokenize.generate_tokens(io.StringIO(path.read_text()).readline):
            if tok.type == tokenize.NUMBER and complex(eval(tok.string)).real in values:  # a literal's value (hex, complex, underscores)
                found.append(f"{path.relative_to(ROOT)}:{tok.start[0]}: {tok.string}")
    assert not found, "the seed's figures outside workbench/seed.py: " + "; ".join(found)


FIGURES = re.compile(r"<!-- figures: (?P<files>[^;>]+?)(?:; settings: (?P<settings>[^>]*?))? -->\n(?P<para>.*?)(?:\n\n|\Z)", re.S)
NUMBER = re.compile(r"\d+(?:\.\d+)?")


def figure_paragraphs(text: str):
    """``(files, settings, paragraph)`` of each README paragraph marked as quoting benchmark records."""
    for m in FIGURES.finditer(text):
        yield [f.strip() for f in m["files"].split(",")], set((m["settings"] or "").split()), m["para"]


def unknown_numbers(para: str, settings: set, records: list[str]) -> list[str]:
    """The numbers of ``para`` that are neither settings nor in a record (its header's date, commit,
    machine and wall time do not count; its command does)."""
    known = set(settings)
    for r in records:
        body = "\n".join(ln for ln in r.splitlines() if not ln.startswith(("# date:", "# commit:", "# machine:", "# wall time:")))
        known |= set(NUMBER.findall(body))
    return [n for n in NUMBER.findall(para) if n not in known]


def test_every_measured_figure_in_the_readme_is_in_its_benchmark_record():
    """Issue 23: the README's measured figures come from a benchmark's recorded output
    (``benchmarks/record.py``) or the committed report; a paragraph marked ``<!-- figures: FILE -->``
    may hold no number that is not in FILE (or listed as a setting in the marker)."""
    text = (ROOT / "README.md").read_text()
    marked = list(figure_paragraphs(text))
    assert len(marked) >= 8, "the README's measured paragraphs are marked with the record they quote"
    for files, settings, para in marked:
        for f in files:
            assert (ROOT / f).is_file(), f"README quotes {f}, which does not exist"
        missing = unknown_numbers(para, settings, [(ROOT / f).read_text() for f in files])
        assert not missing, f"README paragraph quoting {', '.join(files)}: {missing} not in the record ({para[:80]}...)"


def test_the_figures_check_can_fail():
    text = "<!-- figures: r.txt; settings: 60 -->\nan hour (60 min) in 4.587 s and 9999.5 s\n\nnot marked: 123\n"
    [(files, settings, para)] = list(figure_paragraphs(text))
    assert files == ["r.txt"] and settings == {"60"}
    assert unknown_numbers(para, settings, ["# date: 2026-12-15 9999.5\none hour in 60 s batches  3600  4.587"]) == ["9999.5"]


def test_the_committed_figures_file_is_the_committed_report():
    """``reports/committed/paper/figures.txt`` (the main-job figures the README's prose quotes) is
    what ``python -m workbench.report.readme`` writes from the committed metrics.json."""
    import json

    from workbench.report.readme import COMMITTED, figures_text

    assert (COMMITTED / "figures.txt").read_text() == figures_text(json.loads((COMMITTED / "metrics.json").read_text())), (
        "reports/committed/paper/figures.txt differs from metrics.json: run `python -m workbench.report.readme`"
    )


def test_the_readme_generator_checks_without_writing_and_its_help_writes_nothing(capsys):
    """``python -m workbench.report.readme --check`` says whether the README's results block and
    figures.txt are up to date (they are, on main) and ``--help`` only prints its usage."""
    from workbench.report.readme import COMMITTED, main

    files = [ROOT / "README.md", COMMITTED / "figures.txt"]
    before = [(f.read_bytes(), f.stat().st_mtime_ns) for f in files]
    assert main(["--check"]) == 0
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "usage: python -m workbench.report.readme" in capsys.readouterr().out
    assert [(f.read_bytes(), f.stat().st_mtime_ns) for f in files] == before


def test_the_readme_generator_check_finds_a_stale_block_and_writes_nothing(tmp_path, monkeypatch):
    """``--check`` on a README whose block is stale: exit 1, nothing written; the rewrite mends it."""
    import shutil

    import workbench.report.readme as R

    committed = tmp_path / "reports" / "committed" / "paper"
    committed.mkdir(parents=True)
    for name in ("metrics.json", "figures.txt"):
        shutil.copy(R.COMMITTED / name, committed / name)
    text = (ROOT / "README.md").read_text()
    stale = text.replace(R.readme_block(text), "a stale block")
    (tmp_path / "README.md").write_text(stale)
    monkeypatch.setattr(R, "REPO", tmp_path)
    monkeypatch.setattr(R, "COMMITTED", committed)
    assert R.main(["--check"]) == 1
    assert (tmp_path / "README.md").read_text() == stale
    assert R.main([]) == 0 and R.main(["--check"]) == 0
    assert (tmp_path / "README.md").read_text() == text
