"""Privacy audits: the paper's server-side attacks on a private network (``network``) and face
blurring by the sensor filter (``sensor``)."""
