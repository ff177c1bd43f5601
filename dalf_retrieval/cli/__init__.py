"""The ``dalf-retrieve`` command line: a thin shell over the library, a module per group of
commands, each mapping its options onto library calls. The modules register their commands
on ``app`` when imported, in the order ``--help`` lists them."""

from .app import app
from . import index  # noqa: F401,E402  index, query, match, info, remove, restore, list, check, snapshot
from . import objects  # noqa: F401,E402  identify, groups
from . import service  # noqa: F401,E402  serve, bench-serve
from . import benchmark  # noqa: F401,E402  benchmark, make-dataset, demo, bench-retrieval, bench-defaults
from . import model  # noqa: F401,E402  extract, validate, train, bench-extract

__all__ = ["app"]
