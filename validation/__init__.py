"""validation: the ground floor every package stands on. One vocabulary for bad
input: a ``Problem`` names the file, line, item, key and value and says what
is allowed (``problems.py``); TOML files are read and their tables checked
against a schema of ``Field`` s with those problems (``toml.py``).

It imports nothing of selfcam's, so ``rig``, ``selfcam_data``, ``selfcam_jax``
and ``scheduler`` may all import it."""
