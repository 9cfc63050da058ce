"""rehab-pam: the server, the live engine and the ``rehab`` command."""

__version__ = "0.1.0"  # the one version source (pyproject reads it; the API and ``rehab --version`` show it)
