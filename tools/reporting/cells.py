"""How a number is written in a table: a point and its interval, a p-value, a plain number, the IQM cell
(no number below MIN_SEEDS seeds), and a table's two header lines."""

import functools

from .aggregates import MIN_SEEDS, iqm_ci


def interval(point, ci, digits=1, sign=""):
    return f"{point:{sign}.{digits}f} [{ci[0]:{sign}.{digits}f}, {ci[1]:{sign}.{digits}f}]"


def fmt_p(p):
    return "n/a" if p is None else f"{p:.1e}" if p < 1e-4 else f"{p:.4f}"


def fmt(x, digits=1):
    return "n/a" if x is None else f"{x:.{digits}f}"


def header(*cells):
    return ["| " + " | ".join(cells) + " |", "|" + "-|" * len(cells)]


@functools.cache
def iqm_cell(values, digits=1):
    """'IQM [CI]' of a tuple of per-seed values, or no number at all below MIN_SEEDS seeds."""
    return interval(*iqm_ci(values), digits=digits) if len(values) >= MIN_SEEDS else f"n/a (n < {MIN_SEEDS})"
