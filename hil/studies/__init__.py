"""Studies: the paper reproduction and the realism study."""
