"""Shared fixtures. The tests import the *installed* package (`pip install .`); nothing puts the
source tree on sys.path."""
import pytest

LINEAR = {
    "kind": "linear",
    "A": [[0.9, 0.1], [0.0, 0.8]], "B": [[0.0], [0.5]], "C": [[1.0, 0.0]], "D": [[0.3]],
    "x0": [0.1, 0.0], "parameters": ["D.0.0", "C.0.1"],
}
TRACK = {"terms": [{"type": "track", "outputs": [0], "reference": [1.0], "weight": 1.0},
                   {"type": "smooth", "weight": 1e-3}]}


@pytest.fixture
def plant():
    import diffmpc
    with diffmpc.Plant(LINEAR) as p:
        yield p
