"""Coverage-guided fuzzing (atheris/libFuzzer) of the parsers that face the network and serial lines."""
