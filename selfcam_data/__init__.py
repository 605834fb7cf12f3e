"""selfcam_data: the data-set layer between the rig and training. The on-disk
layout of a data set (``layout.py``), the labels CSV (``labels.py``), and the
tools that make and clean sets: the capture protocol (``collect.py``, its
terminal UI ``collect_ui.py``), synthetic sets from the simulated rig
(``synth_recipe.py``, ``synth.py``), auto-labelling of photo pairs
(``autolabel.py``), review (``review.py``) and the whole-set check (``check.py``).

It may import ``rig`` and ``validation``; ``selfcam_jax`` imports it; ``rig``
never does."""
