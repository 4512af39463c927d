"""Write fjm_controller/fjm_controller/shape_table.py: the min-time planner's voltage-optimal shapes.

Each entry is the linear programme of ``fjm_controller.shaper.voltage_optimal_shape`` at one
value of omega*T (about 25 ms each, 15 of them). The planner reads the table instead of
solving them at start-up or in a tick; tests/test_planner.py checks that it still matches.

Run: .venv/bin/python scripts/shape_table.py
"""

from pathlib import Path

from fjm_controller.shaper import SHAPE_OMEGA_T, voltage_optimal_shape

OUT = Path(__file__).resolve().parent.parent / 'fjm_controller' / 'fjm_controller' / 'shape_table.py'


def main() -> None:
    lines = ['"""Voltage-optimal rest-to-rest shapes of the min-time planner (generated: scripts/shape_table.py).',
             '',
             'SHAPES[i]: power coefficients of s(tau), tau in [0, 1], at omega*T = OMEGA_T[i]',
             '(fjm_controller.shaper.voltage_optimal_shape). Do not edit: regenerate.',
             '"""',
             '',
             f'OMEGA_T = {tuple(SHAPE_OMEGA_T)!r}',
             '',
             'SHAPES = (']
    for wt in SHAPE_OMEGA_T:
        coeffs = voltage_optimal_shape(wt)
        lines.append('    (')
        for i in range(0, len(coeffs), 4):
            lines.append('        ' + ', '.join(f'{c!r}' for c in coeffs[i:i + 4]) + ',')
        lines.append('    ),')
    lines.append(')')
    text = '\n'.join(lines) + '\n'
    OUT.write_text(text)
    print(f'wrote {OUT} ({len(SHAPE_OMEGA_T)} shapes)')


if __name__ == '__main__':
    main()
