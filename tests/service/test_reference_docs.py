"""docs/parameters.md and docs/settings.md are generated from the models; regenerate with `deformreg docs -o docs`."""
from __future__ import annotations

from pathlib import Path

import solver
from service.cli import main as cli
from service.cli.reference_docs import reference_files
from service.settings import Settings

REPO = Path(__file__).resolve().parents[2]


def test_committed_reference_docs_are_up_to_date():
    for name, text in reference_files().items():
        committed = (REPO / "docs" / name).read_text(encoding="utf-8")
        assert committed == text, f"docs/{name} is out of date: run `deformreg docs -o docs`"


def test_every_field_and_setting_is_listed():
    files = reference_files()
    for model in (solver.RegistrationParams, solver.SequenceParams):
        for name in model.model_fields:
            assert f"| `{name}` |" in files["parameters.md"], name
    for name in Settings.model_fields:
        assert f"| `DEFORMREG_{name.upper()}` |" in files["settings.md"], name


def test_sections_are_headings_in_order():
    text = reference_files()["parameters.md"]
    titles = [s.title for s in solver.params.REGISTRATION_SECTIONS + solver.sequence.params.SEQUENCE_SECTIONS]
    positions = [text.index(f"### {title}\n") for title in titles]
    assert positions == sorted(positions)


def test_cli_writes_the_files(tmp_path):
    assert cli.main(["docs", "-o", str(tmp_path)]) == 0
    for name, text in reference_files().items():
        assert (tmp_path / name).read_text(encoding="utf-8") == text
