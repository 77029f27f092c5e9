"""``synxray serve``: a live C-arm simulator in the browser.

One CT, chosen on the command line, stays resident in C-arm projectors
(:class:`synxray.CarmProjector`); a single page turns the C-arm with sliders
and the keyboard and receives each view over a WebSocket.

- :mod:`synxray.serve.request` -- the request message: fields, ranges, validation.
- :mod:`synxray.serve.simulator` -- rendering, display mapping and the frame format.
- :mod:`synxray.serve.app` -- the Starlette app and the newest-request-only scheduling.

Needs the ``serve`` extra (Starlette, uvicorn, websockets).
"""

from synxray.serve.request import MAX_MESSAGE_BYTES, Limits, RequestError, ViewRequest, parse_request
from synxray.serve.simulator import Simulator, decode_frame, display_image, encode_frame

__all__ = [
    "Simulator",
    "ViewRequest",
    "Limits",
    "RequestError",
    "parse_request",
    "MAX_MESSAGE_BYTES",
    "encode_frame",
    "decode_frame",
    "display_image",
    "create_app",
]


def create_app(sim):
    """The web app for ``sim`` (see :func:`synxray.serve.app.create_app`)."""
    from synxray.serve.app import create_app as _create

    return _create(sim)
