"""The application: the `sightline` command line, the scenario launcher, experiments, demo, benchmarks."""
