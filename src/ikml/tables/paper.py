"""The paper's published numbers, read from one data file (``paper.json`` beside this module).

Tables 2 and 3 (the tuned SA and AFSA parameters, keyed by ikml's config keys), Table 4 (the
learned predictors) with Appendix 1 (the polynomial degree sweep), and Table 5 (the methods).
Every key is the name of ikml's own column for the same quantity (``fitness_mm``,
``worst_fitness_mm``, ``avg_time_s``, ``success_rate`` as a fraction), so a paper row sits beside
ours without translation. The report and the benchmarks read it from here, nowhere else.
"""

from __future__ import annotations

import copy
import json
from functools import cache
from importlib import resources
from typing import Any

__all__ = ["paper_table4_row", "paper_table5_row", "paper_tables"]


@cache
def _load() -> dict[str, Any]:
    return json.loads(resources.files("ikml.tables").joinpath("paper.json").read_text())


def paper_tables() -> dict[str, Any]:
    """The whole data file (a fresh copy: callers may change it)."""
    return copy.deepcopy(_load())


def paper_table4_row(model: str) -> dict[str, float]:
    """The paper's Table 4 row of a model label (``linear``, ``poly``, ``tree``, ``ffnn``), or its
    Appendix 1 row for ``poly_d<k>`` (the degree sweep's labels); ``{}`` when the paper has none."""
    tables = _load()
    if model.startswith("poly_d"):
        return dict(tables["appendix1_poly_degree"].get(model.removeprefix("poly_d"), {}))
    return dict(tables["table4"].get(model, {}))


def paper_table5_row(method: str) -> dict[str, float]:
    """The paper's Table 5 row of a method name, ``{}`` when the paper has none. Variants of a
    paper method compare with its row (``dtnr_paper`` with DTNR; ``lm``, our damped Newton, with
    NR: the paper's only Newton-family method)."""
    tables = _load()
    return dict(tables["table5"].get(tables["table5_aliases"].get(method, method), {}))
