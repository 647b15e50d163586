"""Browser tools on viser: the annotation tool (annotate.py, with its editable draft in
draft.py), the dataset viewer (view.py), what they share (scene.py), and a headless
Chromium that tests and screenshots drive them with (headless.py)."""
