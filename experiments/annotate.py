"""The annotation tool in the browser: click annotation.json on the scanned meshes.

    python experiments/annotate.py --demo demos/hang_mug_0          # open http://127.0.0.1:8080
    python experiments/annotate.py --demo DIR --library libraries/mug   # with the alignment preview
    python experiments/annotate.py --demo DIR --screenshot page.png  # PNG of the page, exit

Opens DIR/annotation.json when it exists (else starts empty) and saves it there through
the project's validator (atomic write). shapegen_jax/browser/annotate.py says what the
page shows and does.
"""

from shapegen_jax.runs import browser_tools
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli

define_run_flags(browser_tools.AnnotateConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(browser_tools.AnnotateConfig, {})
    screenshot = browser_tools.annotate(config, workspace)
    if screenshot:
        print(f"wrote {screenshot}")


if __name__ == "__main__":
    cli.run(main)
