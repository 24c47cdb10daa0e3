"""Train a siglona policy: ``python train.py +experiment=siglona`` (see conf/ and the README)."""

import hydra
from hydra.core.hydra_config import HydraConfig


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg):
    from siglona.rl.trainer import train

    return train(cfg, HydraConfig.get().runtime.output_dir)


if __name__ == "__main__":
    main()
