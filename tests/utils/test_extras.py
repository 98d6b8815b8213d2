"""Optional extras: a feature whose dependency is missing fails naming the extra to install."""

import sys

import pytest

from ovmap.errors import MissingExtraError
from ovmap.utils.extras import EXTRAS, require


@pytest.mark.parametrize("module", sorted(EXTRAS))
def test_a_missing_extra_is_named(monkeypatch, module):
    extra, package = EXTRAS[module]
    monkeypatch.setitem(sys.modules, module, None)  # the import now fails as when not installed
    with pytest.raises(MissingExtraError, match=rf"pip install 'ovmap\[{extra}\]'") as err:
        require(module, "the feature")
    assert package in str(err.value) and isinstance(err.value, ImportError)


def test_other_import_errors_pass_through(monkeypatch):
    monkeypatch.setitem(sys.modules, "not_an_extra_module", None)
    with pytest.raises(ImportError) as err:
        require("not_an_extra_module", "x")
    assert not isinstance(err.value, MissingExtraError)


def test_the_view_server_names_its_extra(monkeypatch):
    from ovmap.view import app

    monkeypatch.setitem(sys.modules, "viser", None)
    with pytest.raises(MissingExtraError, match=r"ovmap-view needs viser.*ovmap\[view\]"):
        app._start_server("127.0.0.1", 0, None)


def test_sam_names_its_extra(monkeypatch):
    from ovmap.segment2d.sam import load_sam_model

    monkeypatch.setitem(sys.modules, "segment_anything", None)
    with pytest.raises(MissingExtraError, match=r"segmenter=sam needs segment-anything"):
        load_sam_model("vit_b", None)
