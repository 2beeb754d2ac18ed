"""Thin wrapper so `python train.py model=lane decoding=ar` works from a checkout (see mtpp.train)."""

from mtpp.train import main

if __name__ == "__main__":
    main()
