"""``python -m matchgs_train.evaluate``: the command line of the evaluation protocols
(``matchgs_train.eval``, whose ``cli`` module this runs)."""
import sys

from .eval.cli import main

if __name__ == "__main__":
    sys.exit(main())
