"""The filter as data: one layout (``layout``), a compiled kernel (``kernel``)."""
