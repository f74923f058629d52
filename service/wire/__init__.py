"""What samples and estimates look like on the wire: the REST schemas and the codec.

- :mod:`.schemas`: the request and response bodies (pydantic), shared by the REST routes
  and the OpenAPI document.
- :mod:`.codec`: the one sample parser (REST, the fast path and Zenoh), every estimate's
  and every session's body.

Imports the core's plain data and pydantic; no transport.
"""
