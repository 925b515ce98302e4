"""``python -m asm_rs``: the ``asm-rs`` command."""

import sys

from .cli import main

sys.exit(main())
