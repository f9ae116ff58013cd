"""The commands layer: entry points that join layers which must not import each other.

The pipeline (:mod:`nerfgrad.pipeline`) builds scenes and the evaluation
(:mod:`nerfgrad.evaluation`) judges them; a command that needs both (``nerfgrad build`` plans on
the scene it just built) lives here, above both, and calls each in process. ``nerfgrad.cli``
names these functions by string, so ``nerfgrad --help`` imports none of them.
"""
