"""``python -m carfollow.traffic report=reports/quick``: the traffic job (docs/traffic.md)."""

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from ..config import register_configs
from ..errors import reported
from ..train import CONF_DIR
from .job import run

register_configs()


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="traffic")
def main(cfg: DictConfig) -> None:
    with reported():
        run(cfg, HydraConfig.get().runtime.output_dir)


if __name__ == "__main__":
    main()
