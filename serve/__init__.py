"""``spatialvla.serve``: a websocket policy server (openpi's protocol) with dynamic batching, and clients.

- :mod:`.protocol`: the wire names (observation keys, action names, :class:`RequestError`) that server
  and clients share;
- :mod:`.codec`: msgpack-numpy, byte-compatible with ``openpi_client.msgpack_numpy``, strict decoding;
- :mod:`.engine`: request validation and batched ``predict_action`` (:class:`PolicyEngine`);
- :mod:`.batcher`: :class:`DynamicBatcher` (max batch, max wait, bounded queue, worker thread);
- :mod:`.server`: :class:`PolicyServer` and the ``spatialvla-serve`` command;
- :mod:`.client`: :class:`PolicyClient`, :func:`connect_openpi`, :class:`RemotePolicy` (chunk queue,
  temporal ensembling, asynchronous prefetch);
- :mod:`.sim_client`: :class:`ServerBatchPolicy` and ``spatialvla-eval-remote`` (MetaWorld through a server).

Needs the ``[serve]`` extra (``websockets``, ``msgpack``). Importing this package is cheap: names load on
first use.
"""

from importlib import import_module

from ..extras import require_extra

require_extra("serve", "spatialvla.serve")

_EXPORTS = {
    "packb": "codec",
    "unpackb": "codec",
    "CodecError": "codec",
    "ObservationKeys": "protocol",
    "RequestError": "protocol",
    "make_observation": "protocol",
    "make_camera_observation": "protocol",
    "request_from_observation": "protocol",
    "RequestLayout": "protocol",
    "PolicyEngine": "engine",
    "PolicyRequest": "engine",
    "DynamicBatcher": "batcher",
    "PolicyServer": "server",
    "RunningServer": "server",
    "PolicyClient": "client",
    "ServerError": "client",
    "RemotePolicy": "client",
    "OpenpiClientAdapter": "client",
    "connect_openpi": "client",
    "ServerBatchPolicy": "sim_client",
    "ServerChunkPredictor": "sim_client",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module 'spatialvla.serve' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
