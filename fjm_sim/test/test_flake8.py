# Linter test, as in ros2/examples: the package passes ament_flake8 (line length 120).
from pathlib import Path

import pytest
from ament_flake8.main import main_with_errors

PACKAGE = Path(__file__).resolve().parents[1]


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    rc, errors = main_with_errors(argv=[str(PACKAGE), '--linelength', '120'])
    assert rc == 0, f'Found {len(errors)} code style errors / warnings:\n' + '\n'.join(errors)
