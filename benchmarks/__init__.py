"""The benchmark scripts (run each as ``python benchmarks/<name>.py``); :mod:`benchmarks._common` is what they share."""
