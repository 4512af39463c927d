# Linter test, as in ros2/examples: docstrings follow PEP 257 (numpydoc convention).
from pathlib import Path

import pytest
from ament_pep257.main import main

PACKAGE = Path(__file__).resolve().parents[1]


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    rc = main(argv=[str(PACKAGE), '--convention', 'numpy', '--add-ignore',
                    'D100', 'D101', 'D102', 'D103', 'D104', 'D105', 'D107', 'D401'])
    assert rc == 0, 'Found code style errors / warnings'
