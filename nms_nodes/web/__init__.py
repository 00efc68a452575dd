"""The subject's displays as web pages: the server (:mod:`nms_nodes.web.server`), the page
(``static/display.html``) and the statistics of its frame reports
(:mod:`nms_nodes.web.frames`). ROS-free: the ``display`` node wires topics to the server."""

from pathlib import Path

__all__ = ['STATIC']

# the page, its scripts and style (package data)
STATIC = Path(__file__).resolve().parent / 'static'
