"""The statistics plots stay readable at the edges: one detected class is one narrow bar."""

import pyarrow as pa

from piv3etl.stats.plots import classes_figure


def test_a_single_class_is_a_narrow_bar_not_a_full_width_block():
    table = pa.Table.from_pylist([{"media": "image", "top": True, "rank": 1, "class": "person", "instances": 7}])
    fig = classes_figure(table, "image")
    (ax,) = fig.axes
    (bar,) = ax.patches
    lo, hi = ax.get_xlim()
    assert bar.get_height() == 7 and bar.get_width() / (hi - lo) < 0.1
