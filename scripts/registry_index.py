"""Regenerate ``clbench/builtins.json``, the index of the built-in tasks, sequences and methods
that lets ``clbench list`` and name checks run without importing them (then commit it).

    python scripts/registry_index.py
"""

from __future__ import annotations

from clbench.registry import write_index

if __name__ == "__main__":
    print(write_index())
