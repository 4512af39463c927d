"""fjm-compare writes one page: Table 1 with the physical limit, Monte Carlo, robustness curves, cost."""

import json

from fjm_controller.compare import main


def test_fjm_compare_writes_the_report_page(tmp_path):
    out = tmp_path / 'cmp'
    rc = main(['--out', str(out), '--trials', '3', '--duration', '5.5', '--sweep-points', '2',
               '--substeps', '1', '--controllers', 'synergetic', 'pid'])
    assert rc == 0
    md = (out / 'compare.md').read_text()
    # Table 1 with the paper's row and the physical limit of paper-notes.md
    assert '| paper (simulation) | 0.495 |' in md
    assert '0.270 (0.351)' in md and '0.324 (0.414)' in md
    assert '| synergetic, shaper fixed |' in md and '| pid, shaper fixed |' in md
    for png in ('montecarlo_box.png', 'robustness.png', 'cost_of_robustness.png'):
        data = (out / png).read_bytes()
        assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 10_000
        assert f']({png})' in md
    doc = json.loads((out / 'compare.json').read_text())
    assert set(doc['montecarlo']) == {'synergetic', 'pid'}
    assert doc['montecarlo']['pid']['trials'] == 3
    assert set(doc['robustness']['curves']['synergetic']) == {'m', 'k', 'J', 'I', 'l', 'N'}


def test_an_unknown_controller_is_refused_by_name(tmp_path, capsys):
    assert main(['--out', str(tmp_path), '--controllers', 'nope']) == 2
    assert 'nope' in capsys.readouterr().err
