"""Files in the data directory: where they live, how uploads come in, how writes stay whole.

    layout.py          DataLayout: paths in the data directory; ids
    uploads.py         the streaming multipart receiver (limit, hostile names)
    ingest.py          parse + validate an upload (in parser_pool.py's child process), store it as .npz
    parser_pool.py     ParserPool: the child processes that parse uploads (one file per process, retried alone)
    orphans.py         files a crash left behind (no row, or stale temp files), found for the runner to delete
    precheck.py        refuse allocation bombs by their headers before any parser runs
    atomic.py          atomic writes: temp file, fsync, rename
    storage_errors.py  disk full -> 507, unwritable data directory -> 503
"""
