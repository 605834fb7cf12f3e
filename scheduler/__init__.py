"""scheduler: the orchestrating layer. The roster file, one night's run, the
long-running nightly service, and the ``selfcam`` command line. It is the only
package that imports both ``rig`` and ``selfcam_jax``."""
