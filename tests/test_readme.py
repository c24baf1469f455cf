"""The README is a newcomer's guide: every setting the service reads is in its table."""

from __future__ import annotations

import re
from pathlib import Path

from app.core.config import Settings

README = Path(__file__).resolve().parents[1] / "README.md"


def test_every_setting_is_in_the_readmes_configuration_table() -> None:
    rows = [line for line in README.read_text().splitlines() if line.startswith("| `ATDN_")]
    named = {m.group(1) for line in rows for m in re.finditer(r"`ATDN_([A-Z0-9_]+)`", line.split("|")[1])}
    fields = {name.upper() for name in Settings.model_fields}
    assert not fields - named, f"settings missing from README's table: {sorted(fields - named)}"
    assert not named - fields, f"README's table names settings that do not exist: {sorted(named - fields)}"
