"""Thin wrapper so `python eval.py ckpt_path=... data=...` works from a checkout (see mtpp.eval)."""

from mtpp.eval import main

if __name__ == "__main__":
    main()
