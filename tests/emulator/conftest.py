from cell.emulator.testing import emulator, free_loopback, sdk  # noqa: F401  (fixtures)
