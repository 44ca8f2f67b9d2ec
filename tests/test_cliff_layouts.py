"""The layout search (experiments/cliff_layouts.py): its candidates and its exact scoring, on a few layouts."""

import sys
from pathlib import Path

import pytest

from ecjax.envs import cliff

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import cliff_layouts  # noqa: E402


@pytest.fixture(scope="module")
def cands():
    return cliff_layouts.candidates(max_length=5)


def test_candidates_are_distinct_fit_the_text_and_hold_the_named_layouts(cands):
    reach = [cliff_layouts._reachable(b) for b in cands]
    assert len(set(reach)) == len(cands) > 100
    for b in cands:
        p = cliff.find_passage(b)
        assert p is not None and 1 <= len(p) <= 5
        assert all(4 <= c <= 10 and r <= 2 for r, c in b)
    for name in ("wall", "corridor"):
        assert cliff_layouts._reachable(cliff.LAYOUTS[name]) in set(reach), name
    assert cliff.LAYOUTS[cliff.DEFAULT_LAYOUT] in cands


@pytest.mark.slow  # a study's scoring; the layouts' own exact checks stay in the default suite
def test_exact_scoring_of_the_named_layouts():
    names = sorted(cliff.LAYOUTS)
    rows = dict(zip(names, cliff_layouts.exact_facts([cliff.LAYOUTS[n] for n in names])))
    assert rows["wall"]["opt_crosses"] and rows["wall"]["map_crosses"] and not rows["wall"]["a03_stays_left"]
    assert rows["corridor"]["opt_crosses"] and rows["corridor"]["map_crosses"] and rows["corridor"]["a03_stays_left"]
    d = rows[cliff.DEFAULT_LAYOUT]
    assert all(d[s] for s in ("opt_crosses", "a03_stays_left", "map_crosses"))
    g = 0.99
    for r in rows.values():  # along row 2: three greens after 1, 2, 3 moves, the goal on the 13th
        assert r["v_star"] == pytest.approx(g ** 12 + 0.01 * (1 - g) * (g + g ** 2 + g ** 3), abs=1e-12)


@pytest.mark.parametrize("argv, word", [(["--seeds", "0"], "--seeds"), (["--found", "2"], "--found"),
                                        (["--max-length", "0"], "--max-length")])
def test_search_refuses_bad_input_and_writes_nothing(tmp_path, capsys, argv, word):
    with pytest.raises(SystemExit) as e:
        cliff_layouts.main(argv + ["--out", str(tmp_path)])
    assert e.value.code == 2 and word in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
