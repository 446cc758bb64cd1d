"""``python -m conecal``: the same entry as the ``conecal`` console script (:func:`conecal._entry.main`)."""

import sys

from conecal._entry import main

if __name__ == "__main__":  # pragma: no cover - run as python -m conecal
    sys.exit(main())
