"""The wynda service: the numeric core (`service.engine`) and, around it, the I/O shell."""
