"""focusd from Python: the shared-memory message layouts (`focusd.shm`, ctypes, no
dependencies) and the zero-copy stack reader (`focusd.reader`, PyPI `iceoryx2` + numpy)."""
