"""The viewer in the browser: play a generated zarr, a demo folder, or closed-loop rollouts.

    python experiments/view.py generated/hang_mug_0.zarr            # open http://127.0.0.1:8080
    python experiments/view.py demos/hang_mug_0 --compare generated/hang_mug_0.zarr
    python experiments/view.py --rollouts results/eval_policy_hang_mug   # rollouts with verdicts
    python experiments/view.py PATH --screenshot view.png     # PNG of the page, exit

shapegen_jax/browser/view.py says what the page shows.
"""

import dataclasses

from shapegen_jax.errors import ConfigError
from shapegen_jax.runs import browser_tools
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli

define_run_flags(browser_tools.ViewConfig)


def main(argv):
    config, _ = run_from_flags(browser_tools.ViewConfig, {})
    if len(argv) > 2:
        raise ConfigError(f"path: one PATH argument, got {argv[1:]} (more go to --compare)")
    if len(argv) == 2:
        config = dataclasses.replace(config, path=argv[1])
    screenshot = browser_tools.view(config)
    if screenshot:
        print(f"wrote {screenshot}")


if __name__ == "__main__":
    cli.run(main)
