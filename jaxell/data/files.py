"""Reading a dataset's files with errors that name the file and the key or line: the helpers
every reader of ``jaxell.data`` uses (implemented in ``jaxell.data._files``), public for the
readers outside the package (``jaxell.detections``) and for users' own formats.

A missing file, malformed JSON, a missing key or a value of the wrong shape is reported the
same way: a ``FileNotFoundError`` or ``ValueError`` whose message starts with the path and names
the key (``objects[3].ellipsoid.R``) or the line.
"""

from jaxell.data._files import (
    as_array,
    as_int,
    as_rotation,
    get,
    key_path,
    read_image,
    read_json,
    read_rgb,
    require_dir,
    require_file,
)

__all__ = [
    "as_array",
    "as_int",
    "as_rotation",
    "get",
    "key_path",
    "read_image",
    "read_json",
    "read_rgb",
    "require_dir",
    "require_file",
]
