"""Command-line entry points of sdprior (``sdprior``) and, later, pmapnet (``pmapnet``)."""
