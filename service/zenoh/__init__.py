"""The service's Zenoh rooms. :mod:`.access`: the users file (Zenoh usrpwd) and the access
control the service installs when it is the plants' router. (The bridge and the publisher
thread are :mod:`service.zenoh_bridge` and :mod:`service.zenoh_publisher`.)"""
