"""Peer servers for ``python -m bench.peers``: the same ONNX served by other frameworks."""
