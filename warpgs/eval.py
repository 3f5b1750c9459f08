"""Entry point of ``python -m warpgs.eval`` (the code lives in warpgs.evaluate)."""

from .evaluate import main

if __name__ == "__main__":
    main()
