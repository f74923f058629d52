"""Plant classes: the equations of each class of plants the project estimates, written once.

Imports nothing of the project: the filters, training, the service and the clients all
import this package, never the other way round.
"""
