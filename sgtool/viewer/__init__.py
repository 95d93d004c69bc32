"""The browser viewer of a run: ``sgtool view RUN`` and ``sgtool slam ... --view``.

    scene.py     what is drawn, as plain numpy arrays: splats, labels, trajectories, objects
    objects.py   reads ``objects.json`` (object instances with boxes)
    server.py    the viser server and its GUI (colour mode, class filter, layers, click-to-fly)
    live.py      the viewer fed from a running SLAM pipeline every N frames

Only ``server.py`` and ``live.py`` import viser (an optional extra: ``pip install sgtool[viz]``).
"""
