"""Source demos: the folder format a robot user records (format.py) and the paper's
annotation.json schema (annotation.py).

    from shapegen_jax import demo
    source = demo.load_demo("demos/hang_mug_0", library_categories=["mug"])
    source.objects["mug"].poses          # [L, 4, 4] canonical mug -> camera
    source.annotation.objects["mug"].functionals[0].points   # [P, 3] canonical, metres
"""

from shapegen_jax.demo.annotation import (
    MODES,
    Annotation,
    Functional,
    ObjectAnnotation,
    load_annotation,
    parse_annotation,
)
from shapegen_jax.demo.format import (
    KEYPOINT_TOLERANCE,
    RIGIDITY_TOLERANCE,
    CameraMeta,
    DemoObject,
    SourceDemo,
    load_canonical_mesh,
    load_demo,
    write_demo,
)

__all__ = [
    "KEYPOINT_TOLERANCE", "MODES", "RIGIDITY_TOLERANCE", "Annotation", "CameraMeta",
    "DemoObject", "Functional", "ObjectAnnotation", "SourceDemo", "load_annotation",
    "load_canonical_mesh", "load_demo", "parse_annotation", "write_demo",
]
