"""The I/O layer: the only place (with the CLI and service edges) that reads or writes files."""
