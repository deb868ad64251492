"""Pure wire codecs, one module per device protocol (bytes in, typed values out; no I/O)."""
