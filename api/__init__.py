"""The wire contract of smartedge: every socket message and REST body, defined once.

server/ and edge_client/ import from here; nothing re-declares a field.
"""

from api.version import PROTOCOL_VERSION, SOFTWARE_VERSION

__all__ = ["PROTOCOL_VERSION", "SOFTWARE_VERSION"]
