"""The gallery stage's warning when one fitted object alone rescales the scene a lot."""
from __future__ import annotations

import numpy as np

from core.fitting import FittedObject
from core.pipeline import lone_rescale_note


def _fit(gallery_id, m_per_unit):
    return FittedObject(gallery_id, np.eye(4), 0.6, 0.8, 0.003, np.arange(10), scale_m_per_unit=m_per_unit)


def test_one_object_rescaling_a_lot_is_flagged():
    note = lone_rescale_note([_fit("ycbpottedmeatcan", 0.51), _fit(None, None)], 0.51)
    assert "ycbpottedmeatcan" in note and "0.51×" in note and "Set Scale" in note


def test_small_corrections_and_agreeing_objects_are_not_flagged():
    assert lone_rescale_note([_fit("ycbcrackerbox", 0.9)], 0.9) == ""  # within 1.5×
    assert lone_rescale_note([_fit("ycbcrackerbox", 0.5), _fit("ycbgelatinbox", 0.52)], 0.51) == ""  # two agree
    assert lone_rescale_note([_fit("ycbgelatinbox", 0.5), _fit("ycbgelatinbox", 0.52)], 0.51) == ""  # two of one
