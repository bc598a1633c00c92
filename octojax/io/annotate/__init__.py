"""``octojax annotate``: the two user actions of every view in a browser (paper §4, Figs. 4
and 8) — the pyramid level and the segments inside the arm, the base and tip polygons —
served by a loopback web server from plain HTML/JS, proposals first, saved into the config."""

from octojax.io.annotate.server import AnnotationServer
from octojax.io.annotate.session import AnnotationSession, View, ViewState

__all__ = ["AnnotationServer", "AnnotationSession", "View", "ViewState"]
