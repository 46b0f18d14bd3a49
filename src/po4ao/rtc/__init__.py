"""PO4AO behind real-time software: a bench in its own process behind shared-memory streams, and the controller
that closes the loop through them.

* :mod:`~po4ao.rtc.streams`: the streams (pyshmem) and their layout.
* :mod:`~po4ao.rtc.server`: :func:`serve` runs any loop on its own clock behind the streams, holds the last command
  when a command is late or the controller is gone, and times the loop.
* :mod:`~po4ao.rtc.client`: :class:`SharedMemoryLoop`, the public :class:`~po4ao.loop.AOLoop` over the streams, and
  :func:`control`, an RTC's main loop on it.
* :mod:`~po4ao.rtc.session`: the commands ``po4ao serve-bench``, ``control`` and ``hil`` as functions.

Needs the ``rtc`` extra (``pip install 'po4ao[rtc]'``: pyshmem).
"""

from __future__ import annotations

from po4ao.rtc.client import BenchFinished, BenchLost, ControlRecord, SharedMemoryLoop, control
from po4ao.rtc.server import BenchRecord, ServeSettings, serve, summarise
from po4ao.rtc.streams import StreamError, StreamNames

__all__ = ["BenchFinished", "BenchLost", "BenchRecord", "ControlRecord", "ServeSettings", "SharedMemoryLoop",
           "StreamError", "StreamNames", "control", "serve", "summarise"]
