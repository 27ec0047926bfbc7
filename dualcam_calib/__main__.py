"""``python -m dualcam_calib``: the same CLI as the ``dualcam-calib`` console script."""

from .cli import main

if __name__ == "__main__":
    main()
