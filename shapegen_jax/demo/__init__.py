"""Source demos: the folder a robot user records, its schema and checks (schema.py),
loading (load.py) and writing (write.py), and the paper's annotation.json
(annotation.py).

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
from shapegen_jax.demo.load import load_canonical_mesh, load_demo, load_recording, with_annotation
from shapegen_jax.demo.schema import (KEYPOINT_TOLERANCE, RIGIDITY_TOLERANCE, CameraMeta,
                                      DemoObject, SourceDemo)
from shapegen_jax.demo.write import write_annotation, write_demo

__all__ = [
    "KEYPOINT_TOLERANCE", "MODES", "RIGIDITY_TOLERANCE", "Annotation", "CameraMeta",
    "DemoObject", "Functional", "ObjectAnnotation", "SourceDemo", "load_annotation",
    "load_canonical_mesh", "load_demo", "load_recording", "parse_annotation", "with_annotation",
    "write_annotation", "write_demo",
]
