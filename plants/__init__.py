"""Plant classes: the equations of each class of plants the project estimates, written once.

``declaration`` (the :class:`PlantClass` a plant-class file defines), ``mathns`` (the torch,
numpy and CasADi namespaces its equations run on), ``registry`` (built-in names and files),
``python -m plants check`` (is a class usable?); the built-in classes ``evaporator`` and
``quadruple_tank``.

Imports nothing of the project: the filters, training, the service and the clients all
import this package, never the other way round.
"""
