"""Robustness: the fault-injection campaign and the decoders fuzzer."""
