"""Evaluation: SDF reconstruction metrics, and the kinematic world's success predicates
and open-loop replay.

  predicates.py  the paper's evaluation protocol as geometric checks (REASONS)
  replay.py      ReplayObject, replay / replay_episode / replay_demo -> ReplayResult

The names below are re-exported lazily, so importing e.g. evaluation.reconstruction
does not load the synthetic world. `replay` stays the module (its function is
replay.replay).
"""

_LAZY = {
    "REASONS": "shapegen_jax.evaluation.predicates",
    "ReplayObject": "shapegen_jax.evaluation.replay",
    "ReplayResult": "shapegen_jax.evaluation.replay",
    "replay_demo": "shapegen_jax.evaluation.replay",
    "replay_episode": "shapegen_jax.evaluation.replay",
}

__all__ = list(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
