"""The mutation check (``tests/mutations.py``) itself: its list stays true to the source, and it
tells a mutation the tests catch from one they do not."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mutations  # noqa: E402


def test_every_mutation_applies_to_the_source_once():
    mutations.check_list()
    assert len(mutations.MUTATIONS) >= 20
    # and the check refuses a fragment that is not in its file
    bad = mutations.MUTATIONS[0]._replace(old="no such fragment in the controller")
    with pytest.raises(ValueError, match="occurs 0 times"):
        mutations.check_list([bad])


@pytest.mark.slow
def test_the_check_kills_a_wrong_force_and_lets_a_comment_survive():
    killed = next(m for m in mutations.MUTATIONS if m.name == "region_gain")
    # a change of a comment's text changes no result: its tests must pass, so it survives
    harmless = killed._replace(
        name="comment_only",
        old="def force(regions, p: jax.Array) -> jax.Array:",
        new="def force(regions, p: jax.Array) -> jax.Array:  # the same force",
    )
    results = mutations.run([killed, harmless], timeout=600.0, log=lambda s: None)
    assert results is not None, "the unchanged code failed the region tests"
    assert [r["verdict"] for r in results] == ["killed", "SURVIVED"]
