"""The suite's tiers (``tests/tiers.py``): a test that requests a slow fixture, however indirectly, is slow."""

import types

import pytest
from tiers import SLOW_FIXTURES, mark_slow


def test_no_selected_fast_test_requests_a_slow_fixture(request):
    """Among the tests of this session, none outside the slow tier has a slow fixture in its closure (conftest's own
    are the tiny MACE run and the multi-process jobs; test modules declare theirs as they are collected)."""
    assert {"tiny_run", "scale_job"} <= SLOW_FIXTURES
    for item in request.session.items:
        if item.get_closest_marker("slow") is None:
            assert not SLOW_FIXTURES & set(item.fixturenames), item.nodeid


def test_mark_slow_marks_the_requesters_alone():
    class Item(types.SimpleNamespace):
        def add_marker(self, mark):
            self.marks.append(mark.name)

    direct, indirect, plain = (Item(fixturenames=names, marks=[]) for names in
                               (["tiny_run"], ["tmp_path", "evaluated", "tiny_run"], ["tmp_path", "spec"]))
    assert mark_slow([direct, indirect, plain]) == 2
    assert direct.marks == indirect.marks == [pytest.mark.slow.name] and plain.marks == []
