"""The colours of every view and report: one module, so the map, the time series, the HTML and
PDF reports and the plots agree, and one test checks them all (tests/test_palette.py).

Two rules, both measured, not judged by eye:
- **Contrast.** Every line and label reads at 4.5:1 or more (WCAG 2's relative luminance) on
  pure white and on pure black, the two ends of any theme: a colour's luminance L must then lie
  in [0.175, 0.183], and each colour here has L in [0.176, 0.182]. Rerun's dark panel is
  slightly lighter than black and its light one slightly darker than white, so there the same
  colours read at about 4.2-4.3:1; no single colour can do better on both (4.5:1 on Rerun's
  dark grey needs L ≥ 0.196, on its light grey L ≤ 0.16), and a recording cannot know the
  theme it will be shown in.
- **Colour blindness.** At one luminance, colours differ only in hue and chroma, which is
  what deuteranopia and protanopia take away. The runs, the fault and the target were chosen
  (by a search over sRGB at steps of 3, in the band above) to be at least 12 CAM02-UCS units
  apart from each other under normal vision and under full deuteranopia and protanopia (the
  Machado-Oliveira-Fernandes 2009 simulation). Side by side, 1 unit is about a just-noticeable
  difference. In the palette before this one, the logged run and a what-if were 2.3 units
  apart under protanopia and 9.3 under deuteranopia.
"""
from __future__ import annotations

LOGGED = (48, 123, 177)  # steel blue
PREDICTED = (219, 12, 162)  # magenta: drawn over the logged path
OPEN_LOOP = (21, 135, 42)  # green
WHAT_IF = ((57, 129, 114), (36, 105, 255))  # teal, blue (a third what-if takes the first again)
FAULT = (237, 6, 0)  # red
TARGET = (231, 0, 111)  # crimson: the target and its arrival radius
CURRENT = (189, 87, 45)  # brown: the current's arrow (an arrow with its label, not a run)
GRID = (128, 128, 128, 70)  # faint: under everything
FIX = (135, 135, 135)  # the logged GPS fixes: small grey dots under the logged line; opaque, since the viewer
# blends a translucent colour as if it were premultiplied, and on a light theme the dots became a dark smear

RUNS = (LOGGED, PREDICTED, OPEN_LOOP, *WHAT_IF)  # the run colours, which must stay apart
DISTINCT = (*RUNS, FAULT, TARGET)


def what_if(k: int) -> tuple[int, int, int]:
    return WHAT_IF[k % len(WHAT_IF)]

