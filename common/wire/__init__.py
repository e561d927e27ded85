"""The wire: key expressions, msgpack message formats, the 72-byte tag record, Zenoh session helpers."""
