"""``python -m mpclab.bench``: see :mod:`mpclab.bench.cli`."""

from mpclab.bench.cli import cli

if __name__ == "__main__":
    raise SystemExit(cli())
