"""Research paths that the product does not use: dense NMI refinement, render-to-query rounds, the
illumination-invariant camera input, and their benchmarks. They build on app/ and are tested in
tests/research; docs/results.md has what each measured."""
