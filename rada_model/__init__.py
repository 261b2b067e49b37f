"""The RADA model: parameters, dynamics, linearisation, simulator (see the modules).

Pure: importing it changes nothing in the process. Where numba keeps the compiled kernels is the
entry point's choice (``app.runtime.setup``)."""
