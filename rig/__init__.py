"""Thin hardware control for the goniometric rig (DESIGN.md §6). No JAX at module level.

- :mod:`silkjax_rig.grbl` — the GRBL 1.1 driver for the arms (pyserial).
- :mod:`silkjax_rig.sim` — a simulated GRBL controller on a pseudo-terminal, with fault injection.
- :mod:`silkjax_rig.camera` — the camera protocol, a gphoto2 backend and a simulated camera.
- :mod:`silkjax_rig.session` — capture plans executed into datasets, journalled and resumable.
- :mod:`silkjax_rig.plans` — an example plan for the simulated rig.
"""
