"""`python -m trainer ...` is `gestrain ...`."""
from cli import gestrain_main

gestrain_main()
