"""The palette against the two rules its module states: contrast on white and black (WCAG 2),
and distinctness under deuteranopia and protanopia (colorspacious's Machado 2009 simulation,
distances in CAM02-UCS)."""
import itertools

import numpy as np
import pytest

from replay import palette

pytest.importorskip("colorspacious")
from colorspacious import cspace_convert  # noqa: E402

VISIONS = ("normal", "deuteranomaly", "protanomaly")


def luminance(rgb):
    """WCAG 2 relative luminance of an sRGB colour (its own formula, not the module's)."""
    c = np.asarray(rgb[:3], float) / 255
    c = np.where(c <= 0.03928, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return float(c @ [0.2126, 0.7152, 0.0722])


def contrast(a, b):
    la, lb = sorted((luminance(a), luminance(b)), reverse=True)
    return (la + 0.05) / (lb + 0.05)


def seen(rgb, vision):
    """The colour in CAM02-UCS as a person with `vision` sees it (full severity)."""
    c = np.asarray(rgb[:3], float) / 255
    if vision != "normal":
        c = np.clip(cspace_convert(c, {"name": "sRGB1+CVD", "cvd_type": vision, "severity": 100}, "sRGB1"), 0, 1)
    return cspace_convert(c, "sRGB1", "CAM02-UCS")


def closest_pair(colours, vision):
    pts = [seen(c, vision) for c in colours]
    return min((float(np.linalg.norm(pts[i] - pts[j])), colours[i], colours[j])
               for i, j in itertools.combinations(range(len(pts)), 2))


@pytest.mark.parametrize("rgb", [*palette.DISTINCT, palette.CURRENT])
def test_every_line_and_label_reads_at_4_5_to_1_on_white_and_on_black(rgb):
    """Before, the predicted run's label (230, 159, 0) read at 2.3:1 on white."""
    assert contrast(rgb, (255, 255, 255)) >= 4.5
    assert contrast(rgb, (0, 0, 0)) >= 4.5


@pytest.mark.parametrize("vision", VISIONS)
def test_the_runs_the_fault_and_the_target_stay_apart_under_colour_blindness(vision):
    d, a, b = closest_pair(list(palette.DISTINCT), vision)
    assert d >= 12.0, (vision, a, b, d)


def test_the_old_palette_fails_the_same_check():
    """The check can fail: in the palette before this one, the logged run (0, 114, 178) and a
    what-if (148, 103, 189) were 2.3 units apart under protanopia (9.3 under deuteranopia)."""
    old = [(0, 114, 178), (230, 159, 0), (0, 158, 115), (204, 121, 167), (213, 94, 0), (148, 103, 189)]
    assert closest_pair(old, "protanomaly")[0] < 5.0
    assert closest_pair(old, "deuteranomaly")[0] < 12.0


def test_the_views_and_the_runs_take_their_colours_from_the_palette():
    from replay import render

    assert (render.FAULT_COLOR, render.TARGET_COLOR, render.CURRENT_COLOR) == \
        (palette.FAULT, palette.TARGET, palette.CURRENT)
    assert palette.FAULT not in palette.RUNS and palette.TARGET not in palette.RUNS
    assert len(set(palette.DISTINCT)) == len(palette.DISTINCT)
