"""Imported once, by the forkserver of a batch's children (replay.isolation), never elsewhere:
every module a child's command needs, then `gc.freeze()`.

A forked child shares the server's memory page by page until it writes to a page. Python's
collector walks every tracked object and so writes to (and copies) nearly every page of the
server, and then spends its time in the server's objects, none of which the child will free;
frozen, they are left out of every collection the child makes (the technique of CPython's
gc.freeze documentation: "collect, freeze, then fork")."""
from __future__ import annotations

import gc
import importlib

from .isolation import PRELOAD

for _name in PRELOAD:
    importlib.import_module(_name)
gc.collect()
gc.freeze()
