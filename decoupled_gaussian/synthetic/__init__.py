"""Synthetic decoupling scenes with ground truth, made with PyBullet (paper §5.3).

The paper's benchmark drops real objects into scenes with PyBullet and renders
them. We do the same with the meshes that ship in ``pybullet_data``: objects
fall onto a support (ground plane, table or tray) until at rest, then the CPU
TinyRenderer takes

* training views with the objects present (RGB, label masks, metric depth),
* the same views with the objects removed (scene restoration ground truth),
* novel views of the objects alone on a constant background (object ground truth),

and the posed meshes are kept as geometry ground truth. The world frame is
PyBullet's (metres, z up, gravity -z). ``dgs bench`` and ``dgs demo`` both
make their scenes here.

Modules, bottom to top: ``config`` (:class:`~.config.SceneConfig`), ``assets``
(OBJ/URDF meshes), ``physics`` (settling), ``rigs`` (camera poses), ``render``
(TinyRenderer views), ``write`` (the files) and ``scene``
(:func:`~.scene.make_scene`, which runs them in order).
"""
