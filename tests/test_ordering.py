"""The xdist order of tests/conftest.py: the known-slow tests start the workers' slices and
every collected test still runs once."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

from tests.conftest import KNOWN_SLOW, slowest_first

ROOT = Path(__file__).resolve().parent.parent


def test_every_known_slow_test_exists():
    """A renamed test would silently lose its place at the front: the list must name real tests."""
    for _, group in KNOWN_SLOW:
        for nodeid in group:
            path, name = nodeid.split("::")
            source = (ROOT / path).read_text()
            assert re.search(rf"^def {re.escape(name.split('[')[0])}\(", source, re.M), nodeid


def _items(ids):
    return [SimpleNamespace(nodeid=i) for i in ids]


def test_the_slow_tests_start_the_slices_and_nothing_is_lost_or_repeated():
    slow = [group for _, group in sorted(KNOWN_SLOW, key=lambda g: -g[0])]
    ids = [f"a{i}" for i in range(40)] + [i for g in slow for i in g] + [f"b{i}" for i in range(31)]
    for n_workers in (2, 3):
        order = [it.nodeid for it in slowest_first(_items(ids), n_workers)]
        assert sorted(order) == sorted(ids)
        # xdist's worksteal slices: remaining // (workers left), in order
        starts, remaining = [0], len(ids)
        for w in range(n_workers - 1):
            size = remaining // (n_workers - w)
            starts.append(starts[-1] + size)
            remaining -= size
        firsts = {order[s] for s in starts}
        assert slow[0][0] in firsts and slow[1][0] in firsts  # the two longest start two slices
        for group in slow:  # a group (a shared module fixture) runs back to back
            at = [order.index(i) for i in group]
            assert at == list(range(at[0], at[0] + len(group)))
    # tests the list does not name keep their collected order
    order = [it.nodeid for it in slowest_first(_items(ids), 2)]
    rest = [i for i in order if i[0] in "ab"]
    assert rest == [i for i in ids if i[0] in "ab"]
