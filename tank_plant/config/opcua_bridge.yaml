# The OPC UA bridge (tank_plant/opcua_bridge): the tank's PLC in place of the simulated plant.
# Defaults fit the PLC stand-in (python -m tank_plant.opcua_server). Units: m, m^3/s, s.
# The password is never a parameter: security.password_file, else the environment variable
# named by security.password_env.
/**:
  ros__parameters:
    endpoint: opc.tcp://127.0.0.1:4840/tank
    tags:                                   # node ids: ns=INDEX;s=... or nsu=NAMESPACE_URI;s=...
      level: nsu=urn:tank-mpc:plc;s=Tank.Level
      flow_setpoint: nsu=urn:tank-mpc:plc;s=Tank.InletFlowSetpoint
      applied_flow: nsu=urn:tank-mpc:plc;s=Tank.AppliedInletFlow   # "": publish the flow last written
      heartbeat: nsu=urn:tank-mpc:plc;s=Tank.Heartbeat             # "": none
    scaling:                                # engineering value = raw*scale + offset
      level: {scale: 1.0, offset: 0.0}
      flow_setpoint: {scale: 1.0, offset: 0.0}
      applied_flow: {scale: 1.0, offset: 0.0}
    security:
      policy: Basic256Sha256
      mode: SignAndEncrypt
      certificate: ""                       # the bridge's certificate (DER or PEM)
      private_key: ""                       # its private key (PEM)
      server_certificate: ""                # the PLC's certificate, the only one trusted
      application_uri: urn:tank-mpc:opcua-bridge   # as in the bridge certificate's SAN
      user: tank
      password_file: ""                     # first line: the password
      password_env: TANK_OPCUA_PASSWORD     # used when password_file is ""
    request_timeout: 0.5                    # wall s for the PLC to answer a request (< sample_time)
    reconnect:
      initial_delay: 0.5                    # wall s before the first retry
      max_delay: 4.0                        # doubling up to this
    max_age: 1.0                            # a reading older than this (its source timestamp) is stale; 0: not checked
    autostart: true                         # configure and activate at start (false: drive the lifecycle)
