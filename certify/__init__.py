"""funnel-certify: Monte-Carlo certification of GP-learned funnel controllers.

The library entry point is :func:`certify.pipeline.certify`; the CLI, the SDK and the service
are thin shells over it.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("funnel-certify")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0+unknown"
