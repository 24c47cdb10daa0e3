"""Evaluate siglona checkpoints on paper table 1: ``python evaluate.py eval.checkpoints=[...]``."""

import hydra
from hydra.core.hydra_config import HydraConfig


@hydra.main(config_path="conf", config_name="evaluate", version_base="1.3")
def main(cfg):
    from siglona.eval.table1 import evaluate
    from siglona.runtime import input_errors_as_one_line

    return input_errors_as_one_line(evaluate)(cfg, HydraConfig.get().runtime.output_dir)


if __name__ == "__main__":
    main()
