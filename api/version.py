"""Protocol and software versions carried by every message."""

# Bump on any incompatible change of a socket message; the server refuses other versions by name.
PROTOCOL_VERSION = 1
SUPPORTED_PROTOCOL_VERSIONS = frozenset({1})
SOFTWARE_VERSION = "0.1.0"
