"""The robot emulator: a separate process that behaves like RADA on the wire protocol."""
