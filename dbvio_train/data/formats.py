"""The loaders' text-file parsing lives in the runtime (:mod:`dbvio_runtime.formats`), which reads
the same files for ``dbvio-run``; re-exported here for the training loaders."""

from dbvio_runtime.formats import (  # noqa: F401
    check_increasing,
    imread_rgb,
    parse_floats,
    parse_ns,
    read_depth_file,
    read_number_rows,
    read_rows,
    require_dir,
    require_file,
)
