"""`python -m nerfgrad` is the `nerfgrad` command."""
import sys

from .cli import main

sys.exit(main())
