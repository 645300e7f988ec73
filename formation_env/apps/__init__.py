"""The applications: the command line, the ``compare`` suite, the paper's reproduction, the
laws' comparison, the scenario library, rollouts and plots, the robots' command line.

This is the only layer that imports both the library (``formation_env``) and ``baselines``;
nothing below imports it (``tests/test_architecture.py`` checks the layers).
"""
