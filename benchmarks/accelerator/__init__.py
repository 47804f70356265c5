"""The parts of benchmarks/gpu_check.py (the accelerator check; its docstring says what it
measures): ``plan`` (what a run measures), ``util``, ``children`` (the child processes that may
crash), ``runner`` (sections, budgets, the hard cap, the report), ``report`` (the markdown) and
``sections/`` (one module a section, in run order)."""
