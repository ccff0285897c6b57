"""Real capture workflow: read takes (C3D, TRC, CSV, NPZ), stabilise the head, fill gaps, fit an
actor's neutral and a marker layout from a take, build actor-specific rigs, augment a dataset.

Modules: :mod:`~lgi_gpu.capture.takes`, :mod:`~lgi_gpu.capture.stabilise`,
:mod:`~lgi_gpu.capture.gaps`, :mod:`~lgi_gpu.capture.layout_from_take`,
:mod:`~lgi_gpu.capture.actor_fit`, :mod:`~lgi_gpu.capture.rig`, :mod:`~lgi_gpu.capture.augment`.
"""
