"""Stand-in package (tests only): see tests/navsim_standin/README.md."""
