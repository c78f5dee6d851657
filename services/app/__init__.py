"""The application above the library and the services: the ``saavn`` command and its sub-commands (data, env,
train/eval, report, bus, up), the launcher of ``saavn up`` (children supervised on one machine, the bus watch) and
the reports. It imports ``saavn_common`` and the services' option dataclasses; nothing imports it but tests, bench
scripts and the console script."""
