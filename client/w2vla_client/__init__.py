"""w2vla-client: the thin robot-side SDK for the W2-VLA policy server.

It must import without torch, transformers or any server module (tests/test_client_is_thin.py proves it).
The contract (proto stubs, codec, errors, transports and the real-time controller) lands with the server and
client issues; this package is their home.
"""

__version__ = "0.1.0"
