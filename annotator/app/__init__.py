"""The browser annotation app (viser): ``AnnotationApp(path).start(port=0)``."""

from ._server import AnnotationApp as AnnotationApp

__all__ = ["AnnotationApp"]
