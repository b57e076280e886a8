# `gripd router --config configs/router.yaml`: a Zenoh router between the rigs and their
# clients (docs/api.md, "A fleet behind a router").  Each rig's daemon connects to it:
#
#   gripd run --config configs/sim.yaml --set rig.name=rig1 \
#     --set api.mode=client --set 'api.listen=[]' --set 'api.connect=[tcp/127.0.0.1:7446]' \
#     --set api.auth.user=operator --set api.auth.password_file=configs/sim-operator.password
#
# and clients only to the router: gripctl --connect tcp/127.0.0.1:7446 ... list
#
# The users file and the roles are the daemons' (api.auth): the router checks every
# session's password and enforces the operator/viewer rules for every rig behind it.
# Development-only secrets, as in configs/sim.yaml: give a real router its own users file
# (mode 0600) and each rig its own account, listed among the operators.
router:
  listen: [tcp/127.0.0.1:7446]   # loopback; a lab router listens on its LAN address
  lease_s: 2.0                   # rigs and clients drop a router silent this long
  auth:
    required: true
    users_file: configs/sim-users.txt
    operators: [operator]
    viewers: [viewer]
