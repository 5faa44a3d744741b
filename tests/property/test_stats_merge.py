"""Hypothesis properties: partial statistics of any split of the data merge to the statistics of the whole, and
class-agnostic NMS keeps a set of boxes no two of which overlap beyond the threshold."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from piv3etl.config import StatsConfig
from piv3etl.detect.base import box_iou, nms_class_agnostic
from piv3etl.stats.partials import colour_partial, depth_partial, merge

CFG = StatsConfig(hue_bins=12, saturation_bins=7, value_bins=9)
images = arrays(np.uint8, st.tuples(st.integers(1, 24), st.integers(1, 24), st.just(3)))
depths = arrays(
    np.uint16, st.tuples(st.integers(1, 24), st.integers(1, 24)), elements=st.one_of(st.just(0), st.integers(0, 25_000))
)


def _equal(a, b):
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@settings(max_examples=60, deadline=None)
@given(image=images, cuts=st.lists(st.floats(0, 1), max_size=4))
def test_colour_partials_of_row_bands_merge_to_the_whole(image, cuts):
    rows = sorted({int(c * image.shape[0]) for c in cuts} | {0, image.shape[0]})
    bands = [image[a:b] for a, b in zip(rows, rows[1:]) if b > a]
    whole = colour_partial(image, CFG)
    assert _equal(merge(colour_partial(b, CFG) for b in bands), whole)
    assert all(int(whole[c].sum()) == image.shape[0] * image.shape[1] for c in ("red", "saturation", "value"))


@settings(max_examples=40, deadline=None)
@given(parts=st.lists(images, min_size=1, max_size=4), order=st.randoms(use_true_random=False))
def test_merging_is_order_free_and_equals_computing_on_everything(parts, order):
    everything = np.concatenate([p.reshape(-1, 3) for p in parts])[None]
    partials = [colour_partial(p, CFG) for p in parts]
    order.shuffle(partials)
    assert _equal(merge(partials), colour_partial(everything, CFG))


@settings(max_examples=60, deadline=None)
@given(depth=depths, split=st.floats(0, 1))
def test_depth_partials_merge_and_count_validity_exactly(depth, split):
    cut = int(split * depth.shape[0])
    h1, v1, t1 = depth_partial(depth[:cut], CFG)
    h2, v2, t2 = depth_partial(depth[cut:], CFG)
    hist, valid, total = depth_partial(depth, CFG)
    assert (v1 + v2, t1 + t2) == (valid, total) == (int((depth > 0).sum()), depth.size)
    assert _equal(merge([h1, h2]), hist)
    in_range = ((depth >= CFG.depth_min_mm) & (depth < CFG.depth_max_mm)).sum()
    assert int(hist["depth_mm"].sum()) == int(in_range)


boxes = st.lists(
    st.tuples(st.floats(0, 90), st.floats(0, 90), st.floats(1, 40), st.floats(1, 40), st.floats(0.01, 1)),
    min_size=0,
    max_size=25,
)


@settings(max_examples=80, deadline=None)
@given(items=boxes, iou=st.floats(0.1, 0.9))
def test_nms_keeps_no_overlapping_pair_and_every_dropped_box_has_a_better_cover(items, iou):
    b = np.array([[x, y, x + w, y + h] for x, y, w, h, _ in items]).reshape(-1, 4)
    s = np.array([i[4] for i in items])
    keep = nms_class_agnostic(b, s, iou)
    for n, i in enumerate(keep):
        others = keep[n + 1 :]
        if len(others):
            assert (box_iou(b[i], b[others]) <= iou).all()
    for j in set(range(len(items))) - set(keep.tolist()):
        assert any(s[i] >= s[j] and box_iou(b[i], b[j : j + 1])[0] > iou for i in keep)
