"""design.journals: the journal definitions and the choice of journals."""

import pytest

from design.cli import main
from design.journals import parse_which


def test_unknown_journal_is_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["report", "--journal", "13"])
    assert exc.value.code == 2
    with pytest.raises(ValueError, match="unknown journal"):
        parse_which("7")
    assert parse_which("all") == [9, 10, 11, 12] and parse_which(["12", 9]) == [9, 12]
