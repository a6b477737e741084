"""feedrate-twin workbench: a digital twin of CNC feed drives for feedrate optimization.

The package follows the data flow of the method (see ``docs/develop.md``)::

    machine (simulated plant, test signals) -> ingest -> identify -> twin -> feedrate -> report

Importing the top-level package is cheap: it imports no numerical library.
"""

__version__ = "0.1.0"
