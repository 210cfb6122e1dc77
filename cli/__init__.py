"""The ``cmrl`` command line (installed as ``cmrl_ti.cli``): parse, initialise the runtime, call the library."""
