"""One module per experiment: its Config, its QUICK overrides and run(config, workspace).

A run composes stages from the library packages, and only a run builds a missing input
(inputs.py: the built-in demos and the default libraries). experiments/<name>.py is the
thin entry point of runs/<name>.py.

  workspace.py        Workspace (--workdir, --quick), flags -> (config, workspace)
  inputs.py           demo folders and libraries, made when a default is missing
  fit_sdfs.py         the neural-SDF benchmark
  train_library.py    Shape Library curation
  eval_correspondence.py  the correspondence benchmark
  make_demo.py        source demos recorded in the embedded world
  generate.py         function-aware generation -> DP3/ManiFlow zarr
  bench_generate.py   generation speed and memory
  replay_setup.py     what both replay tables compose per task
  table_realism.py, table_ablation.py, table_runtime.py   the paper's tables
"""
