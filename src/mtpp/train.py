"""`python train.py model=lane decoding=ar` (`mtpp-train`): the Hydra entry point, which runs the composed config's
stages (mtpp.stages: pre-training or init_from, then the training core, mtpp.fit)."""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from mtpp.cli import CONF_DIR, check_group_options, run_guarded
from mtpp.stages import train


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="train")
def _hydra_main(cfg: DictConfig) -> None:
    run_guarded(train, cfg)


def main() -> None:
    """`mtpp-train` / `python train.py`: an unknown group option (model=foo) is one line and exit code 2 too;
    `hydra.run.dir=<run> ckpt_path=last` resumes with that run's own saved overrides (mtpp.resume); the run folder
    is this process's until it ends, and one that holds a run already takes only its resume (claim_run_dir)."""
    import sys

    from mtpp.resume import claim_run_dir, resume_argv

    sys.argv[1:] = resume_argv(sys.argv[1:])  # a DDP child's argv is left as its rank-0 process rewrote it
    check_group_options("train")
    claim_run_dir(sys.argv[1:])
    _hydra_main()


if __name__ == "__main__":
    main()
