"""The `silkjax` command line: the one layer with side effects."""
