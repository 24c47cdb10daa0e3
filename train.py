"""Train a siglona policy: ``python train.py +experiment=siglona`` (see conf/ and the README)."""

import hydra
from hydra.core.hydra_config import HydraConfig


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg):
    from siglona.rl.trainer import train
    from siglona.runtime import input_errors_as_one_line

    return input_errors_as_one_line(train)(cfg, HydraConfig.get().runtime.output_dir)


if __name__ == "__main__":
    main()
