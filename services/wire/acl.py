"""The secured router's access-control list, from the topic table: each key has one publisher
(`topics.Topic.publisher`), and only that service may put on it. Every service may subscribe,
query and hold its liveliness token on the run's keys, and receives what the router forwards.
An allow list under a default deny, so a put on a wildcard (`selfcal/**`, `selfcal/*/driver/*`)
matches no rule and is refused. deploy/secure/router.json5 holds this list; a test checks that it
is up to date (`python -m services.wire.acl` prints it)."""

from __future__ import annotations

import json

from . import topics

__all__ = ["BEGIN", "END", "access_control", "block_of"]

# the markers around the generated block in deploy/secure/router.json5
BEGIN = "// BEGIN access_control: python -m services.wire.acl writes this block"
END = "// END access_control"

# queryables: the topic whose publisher also answers queries for its latest message
_SERVED = ("estimator/estimate",)
_USERS = ("launch", *topics.SERVICES)  # the launcher subscribes only


def access_control() -> dict:
    """The `access_control` section of the router's zenoh config."""
    bus = f"{topics.PREFIX}/**"
    rules = [
        {"id": "listen", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_subscriber", "query", "liveliness_token", "declare_liveliness_subscriber",
                      "liveliness_query"], "key_exprs": [bus]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": ["put", "reply", "declare_queryable"],
         "key_exprs": [bus]},
    ]
    policies = [{"rules": ["listen", "deliver"], "subjects": list(_USERS)}]
    for service in topics.SERVICES:
        keys = [f"{topics.PREFIX}/*/{t.name}" for t in topics.TOPICS.values() if t.publisher == service]
        if keys:
            rules.append({"id": f"{service} publishes", "permission": "allow", "flows": ["ingress"],
                          "messages": ["put"], "key_exprs": keys})
            policies.append({"rules": [f"{service} publishes"], "subjects": [service]})
        served = [f"{topics.PREFIX}/*/{t}" for t in _SERVED if topics.TOPICS[t].publisher == service]
        if served:
            rules.append({"id": f"{service} answers", "permission": "allow", "flows": ["ingress"],
                          "messages": ["declare_queryable", "reply"], "key_exprs": served})
            policies[-1]["rules"].append(f"{service} answers")
    subjects = [{"id": u, "usernames": [u]} for u in _USERS]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def block_of(text: str) -> dict:
    """The access_control block of a router config's text (between BEGIN and END)."""
    a, b = text.index(BEGIN) + len(BEGIN), text.index(END)
    body = text[a:b].strip().removeprefix("access_control:").strip().rstrip(",")
    return json.loads(body)


if __name__ == "__main__":
    import os
    import sys

    path = os.path.join(os.path.dirname(__file__), "..", "..", "deploy", "secure", "router.json5")
    text = open(path).read()
    a, b = text.index(BEGIN), text.index(END)
    block = json.dumps(access_control(), indent=2).replace("\n", "\n  ")
    with open(path, "w") as f:
        f.write(f"{text[:a]}{BEGIN}\n  access_control: {block},\n  {text[b:]}")
    print(f"wrote the access_control of {os.path.normpath(path)}", file=sys.stderr)
