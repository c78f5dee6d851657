"""The evaluation protocol (docs/evaluation.md): the environment settings by name (``envs``) and named suites
(``suites``), episodes of a policy in one setting (``rollouts.evaluate``, the same ``RolloutActor.step`` training
uses), the recorded episodes (``episode_sampler``), result rows and their store (``results``), tables (``table``),
``saavn eval`` (``tool``, ``output``) and scoring a finished run directory (``run_dirs``)."""
