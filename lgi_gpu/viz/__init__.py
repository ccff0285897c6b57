"""Seeing the result: offscreen renders and videos, an HTML report, an interactive browser preview.

- :mod:`lgi_gpu.viz.render`: moderngl (headless EGL) renders of solved takes, PNG frames and MP4
  (``lgi render``).
- :mod:`lgi_gpu.viz.methods`: LGI and the baselines run side by side on one take (shared below).
- :mod:`lgi_gpu.viz.report`: a self-contained HTML report comparing them (``lgi report``).
- :mod:`lgi_gpu.viz.preview`: a local web page to play, scrub, orbit and drag markers (``lgi preview``).
"""
