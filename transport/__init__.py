"""The only place where bytes, keys and sockets appear: codec, link shaping and the Zenoh bus."""
