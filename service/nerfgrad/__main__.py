"""`python -m nerfgrad` is the `nerfgrad` command."""
import sys

from nerfgrad.cli import main

sys.exit(main())
