"""A shot from start to end, on this machine: the orchestration above the bake
and the evaluation.

    pointsss.shot.render.render(stage_path, frames, out_dir, *, tiles=(2, 2), ...) -> list of frame paths
        (also ``pointsss.render``): every frame's bake, tiles and assembly, and its frame record
    pointsss.shot.study.run_study(stage_path, frame, out_dir, ...) -> Study.1 record
        (``pointsss study``): the shot rendered at many densities and disk settings against a reference

Data flows one way: ``pointsss.bake`` and ``pointsss.evaluate`` never import
this package; the report, the CLI, the services and the farm tasks sit above it
(tests/test_package_layers.py keeps it so).
"""
