"""PDF reports: A4 portrait pages filled top down with the report's sections in the HTML's
order (text, tables set to the page's width, each figure where its section is), in vector, the
fonts embedded as TrueType."""
from __future__ import annotations

import numpy as np

from .figures import _mpl

A4 = (8.27, 11.69)  # inches: every page of a PDF report, the figures' pages included
_MARGIN = 0.55  # inches, left and right
_TOP, _BOTTOM = 0.6, 0.5  # inches
_STYLE = {"title": (14, "bold"), "sub": (8, "normal"), "head": (11, "bold"), "text": (8.5, "normal"),
          "caption": (7.5, "normal"), "cell": (7.5, "normal")}
_LEAD = 1.45  # line height, in font sizes
_FONT = "DejaVu Sans"  # matplotlib's own font: it has every glyph the reports print (Δ, ψ, ±, …, −)


def _text_width(text: str, size: float, weight: str = "normal") -> float:
    """The width of `text` in points, as matplotlib will set it."""
    from matplotlib.font_manager import FontProperties
    from matplotlib.textpath import TextToPath

    prop = FontProperties(family=_FONT, size=size, weight=weight)
    return TextToPath().get_text_width_height_descent(text, prop, ismath=False)[0]


def _wrap_to(text: str, width_pt: float, size: float, weight: str = "normal") -> list[str]:
    """`text` in lines no wider than `width_pt`: at spaces where it can, anywhere where a word
    (a SHA-256, a path) is itself too wide."""
    out, line = [], ""
    for word in text.split(" "):
        trial = f"{line} {word}" if line else word
        if _text_width(trial, size, weight) <= width_pt:
            line = trial
            continue
        if line:
            out.append(line)
        line = ""
        while _text_width(word, size, weight) > width_pt and len(word) > 1:
            k = len(word)
            while k > 1 and _text_width(word[:k], size, weight) > width_pt:
                k -= 1
            out.append(word[:k])
            word = word[k:]
        line = word
    return out + ([line] if line or not out else [])


def table_layout(head, rows, width_pt: float, size: float = _STYLE["cell"][0]):
    """Column widths (points) for a table that fits `width_pt`, and each row's cells as wrapped
    lines: every column gets its natural width while they fit; then the widest columns are
    narrowed, in turn, to a share of what is left, and their cells wrap."""
    gap = 1.2 * size
    cells = [[str(c) for c in r] for r in [head, *rows]]
    n = len(head)
    natural = [max(_text_width(r[i], size, "bold" if k == 0 else "normal") for k, r in enumerate(cells))
               for i in range(n)]
    widths = list(natural)
    room = width_pt - gap * (n - 1)
    while sum(widths) > room:
        i = int(np.argmax(widths))
        others = sum(widths) - widths[i]
        widths[i] = max(room - others, room / n)
        if sum(widths) > room:  # still too wide: every column to its share
            widths = [min(w, room / n) for w in widths]
            break
    wrapped = [[_wrap_to(c, widths[i], size, "bold" if k == 0 else "normal") for i, c in enumerate(r)]
               for k, r in enumerate(cells)]
    return widths, gap, wrapped


def _flow(sections):
    """The report as a flow of blocks, in the order the HTML gives them: (kind, payload)."""
    out = []
    for head, items in sections:
        out.append(("head", head))
        for kind, payload in items:
            if kind == "p":
                out.append(("text", payload))
            elif kind == "ul":
                out += [("bullet", x) for x in payload]
            elif kind == "table":
                out.append(("table", payload))
            elif kind == "figures":
                out.append(("figure", payload))
    return out


class _Pages:
    """A4 pages filled top down. A page holds text and at most one figure: the figure is drawn
    on its own canvas, which becomes the page (resized to A4, its axes, texts and legends moved
    into their box), and the page's text is drawn onto it; all in vector, nothing rasterised."""

    def __init__(self, pdf, plt):
        self.pdf, self.plt = pdf, plt
        self.items, self.fig, self.y = [], None, A4[1] - _TOP  # y: inches from the bottom

    def room(self) -> float:
        return self.y - _BOTTOM

    def line(self, text, style, indent=0.0):
        size, weight = _STYLE[style]
        h = size * _LEAD / 72
        if self.room() < h:
            self.flush()
        self.items.append((_MARGIN + indent, self.y, text, size, weight))
        self.y -= h

    def lines(self, text, style, indent=0.0, first="", cont=""):
        size, weight = _STYLE[style]
        width = (A4[0] - 2 * _MARGIN - indent) * 72 - _text_width(first, size, weight)
        for k, s in enumerate(_wrap_to(text, width, size, weight)):
            self.line((first if k == 0 else cont) + s, style, indent)

    def table(self, head, rows):
        size = _STYLE["cell"][0]
        widths, gap, wrapped = table_layout(head, rows, (A4[0] - 2 * _MARGIN) * 72)
        h = size * _LEAD / 72
        for k, row in enumerate(wrapped):
            height = h * max(len(c) for c in row)
            if self.room() < height:
                self.flush()
            x = _MARGIN
            for i, cell in enumerate(row):
                for m, s in enumerate(cell):
                    w = _text_width(s, size, "bold" if k == 0 else "normal")
                    xi = x if i == 0 else x + widths[i] / 72 - w / 72  # numbers to the right
                    self.items.append((xi, self.y - m * h, s, size, "bold" if k == 0 else "normal"))
                x += (widths[i] + gap) / 72
            self.y -= height
        self.y -= h / 2

    @staticmethod
    def figure_room(fig, caption) -> float:
        """The least room (inches) `fig` takes with its caption: 60 % of its height at the
        page's width; less room than that and it starts the next page."""
        return _Pages._room(fig, _Pages._caption_height(caption))

    @staticmethod
    def _room(fig, cap: float) -> float:
        w, h = fig.get_size_inches()
        return 0.6 * h * min(1.0, (A4[0] - 2 * _MARGIN) / w) + cap

    @staticmethod
    def _caption_height(caption) -> float:
        size = _STYLE["caption"][0]
        return size * _LEAD / 72 * len(_wrap_to(caption, (A4[0] - 2 * _MARGIN) * 72, size)) + 0.1

    def figure(self, fig, caption):
        w, h = fig.get_size_inches()
        cap = self._caption_height(caption)  # the caption is wrapped once here, and once to be set
        scale = min(1.0, (A4[0] - 2 * _MARGIN) / w)
        if self.fig is not None or self.room() < self._room(fig, cap):
            self.flush()
        scale = min(scale, (self.room() - cap) / h)
        bw, bh = w * scale, h * scale
        x0, y0 = (A4[0] - bw) / 2, self.y - bh
        _move_into(fig, (x0 / A4[0], y0 / A4[1], bw / A4[0], bh / A4[1]))
        self.fig = fig
        self.y = y0 - 0.05
        self.lines(caption, "caption")
        self.y -= 0.1

    def flush(self):
        if not self.items and self.fig is None:
            return
        page = self.fig if self.fig is not None else self.plt.figure(figsize=A4)
        for x, y, text, size, weight in self.items:
            page.text(x / A4[0], y / A4[1], text, fontsize=size, weight=weight, family=_FONT, va="top",
                      color="0.25" if size == _STYLE["caption"][0] and weight == "normal" else "k")
        self.pdf.savefig(page)
        if self.fig is None:
            self.plt.close(page)
        self.items, self.fig, self.y = [], None, A4[1] - _TOP


def _move_into(fig, box) -> None:
    """Resize `fig` to an A4 page and move what it holds (axes, figure texts, legends) into `box`
    (x, y, w, h in page fractions), keeping their layout."""
    bx, by, bw, bh = box
    fig.set_size_inches(*A4)
    for ax in fig.axes:
        pos = ax.get_position()
        ax.set_position([bx + pos.x0 * bw, by + pos.y0 * bh, pos.width * bw, pos.height * bh])
    for t in fig.texts:
        x, y = t.get_position()
        t.set_position((bx + x * bw, by + y * bh))
    for leg in fig.legends:
        leg.set_bbox_to_anchor((bx, by, bw, bh), transform=fig.transFigure)


def _pdf(path, title, sub, sections, figs) -> None:
    """A4 portrait pages, the sections in the HTML's order, each figure where its section is
    (a figure too tall for what is left of a page starts the next one), tables set to the
    page's width. Fonts are embedded as TrueType (every glyph the text uses)."""
    from matplotlib.backends.backend_pdf import PdfPages

    plt = _mpl()
    with plt.rc_context({"pdf.fonttype": 42}), \
            PdfPages(path, metadata={"CreationDate": None, "ModDate": None, "Title": title,
                                     "Creator": "auv-replay"}) as pdf:
        pages = _Pages(pdf, plt)
        pages.lines(title, "title")
        pages.lines(sub, "sub")
        flow = _flow(sections)
        for n, (kind, payload) in enumerate(flow):
            if kind == "head":
                nxt = flow[n + 1] if n + 1 < len(flow) else ("text", "")
                need = 1.2 if nxt[0] != "figure" else 0.4 + pages.figure_room(figs[nxt[1]][1], figs[nxt[1]][0])
                if pages.room() < need:  # a heading stays with what follows it
                    pages.flush()
                pages.y -= 0.08
                pages.lines(payload, "head")
            elif kind == "text":
                pages.lines(payload, "text")
            elif kind == "bullet":
                pages.lines(payload, "text", first="• ", cont="   ")
            elif kind == "table":
                pages.table(*payload)
            elif kind == "figure":
                caption, f = figs[payload]
                pages.figure(f, caption)
        pages.flush()
