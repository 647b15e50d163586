"""Evaluation stages: what the benchmarks and the paper's tables measure.

  reconstruction.py  marching-cubes surfaces, Chamfer-L1, normal consistency of SDFs
  heldout.py         the tables' held-out test objects and the eval libraries holding them
  episodes.py        EvalConfig, the tables' episodes per variant, replayed in the world
  fidelity.py        observation fidelity of composites against ground-truth renders
  tables.py          tallies, text tables and bar figures of replay records
  cost_model.py      the paper's cost model T vs teleoperation T', the runtime table
"""
