"""``python -m embrl_jax.cli``: the ``embrl`` command."""

import sys

from embrl_jax.cli import main

if __name__ == "__main__":
    sys.exit(main())
