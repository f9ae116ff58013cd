"""The commands layer: every ``nerfgrad`` entry point but ``serve``, each with the config dataclass
its flags are made from (:mod:`nerfgrad.settings`).

The pipeline (:mod:`nerfgrad.pipeline`) builds scenes and the evaluation
(:mod:`nerfgrad.evaluation`) judges them; they never import each other. The entry points live here,
above both, so a command that needs both (``nerfgrad build`` plans on the scene it just built)
calls each in process, and the layers below hold functions, not command lines. ``nerfgrad.cli``
names these functions by string, so ``nerfgrad --help`` imports none of them.

- :mod:`~nerfgrad.commands.flags`: the one way these commands parse their flags, and the settings
  several of them share;
- :mod:`~nerfgrad.commands.build`: ``build``; :mod:`~nerfgrad.commands.bake`: ``bake``, ``report``;
- :mod:`~nerfgrad.commands.nerf`: ``nerf train``, ``nerf eval``, ``nerf import``;
- :mod:`~nerfgrad.commands.evaluate`: ``eval-geometry``, ``eval-lipschitz``, ``eval-planning``;
- :mod:`~nerfgrad.commands.demo`: ``demo-scene``.
"""
