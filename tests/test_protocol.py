"""The one evaluation protocol: its limits, and every scorer counting a query the same way."""

from __future__ import annotations

import math

import numpy as np

from toolkit.eval.protocol import PROTOCOL, Protocol


def test_localized_is_strictly_within_both_limits() -> None:
    te = [0.0, 0.0999, 0.1, 0.05, 0.05, math.inf, math.nan]
    re = [0.0, 4.99, 1.0, 5.0, 4.0, 1.0, 1.0]
    assert PROTOCOL.localized(te, re).tolist() == [True, True, False, False, True, False, False]
    # one by one, as a person would count them
    assert PROTOCOL.accuracy(te, re) == sum(t < 0.1 and r < 5.0 for t, r in zip(te, re, strict=True)) / 7
    assert PROTOCOL.accuracy([], []) == 0.0
    loose = Protocol(t_limit_m=0.25, r_limit_deg=2.0)
    assert loose.localized([0.2, 0.2], [1.0, 3.0]).tolist() == [True, False]


def test_every_scorer_uses_the_protocol() -> None:
    """The table's per-query success, the localization summary and the bench's score agree with
    the protocol on queries at and around the limits."""
    import importlib.util
    import sys
    from pathlib import Path

    from toolkit.eval.table import _success

    rng = np.random.default_rng(0)
    te = np.concatenate([rng.uniform(0, 0.2, 50), [0.1, 0.0999]])
    re = np.concatenate([rng.uniform(0, 10, 50), [1.0, 5.0]])
    rows = [{"t_err_m": float(t), "r_err_deg": float(r)} for t, r in zip(te, re, strict=True)]
    want = PROTOCOL.localized(te, re)
    assert [_success(q) for q in rows] == want.tolist()
    spec = importlib.util.spec_from_file_location(
        "bench_query", Path(__file__).resolve().parents[1] / "bench" / "query.py")
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("bench_query", bench)  # its dataclasses look their module up
    spec.loader.exec_module(bench)
    assert bench.score(rows)["accuracy"] == want.mean()
