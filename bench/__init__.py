"""deformreg's benchmark: accuracy and speed against ground truth and against the tools users would pick instead.

    python -m bench --quick              # a few minutes, every method
    python -m bench --json results.json  # the full run
    python -m bench --scaling            # time and memory from 1k to 100k source vertices

Modules, one job each:
    case.py       the Case record every method receives
    synthetic.py  generated shapes with an analytic deformation (exact ground truth)
    realdata.py   pairs from ../shared/data (read at run time, never copied)
    methods.py    ours and the baselines behind one call signature
    runner.py     one fresh spawned process per (case, method): time cap, wall time, peak RSS
    metrics.py    errors against ground truth, Chamfer, flipped triangles
    report.py     the Markdown table and the JSON file
    scaling.py    the scaling study and the limits it approaches
    machine.py    CPU, cores, RAM and library versions
"""
