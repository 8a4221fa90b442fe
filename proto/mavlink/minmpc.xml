<?xml version="1.0"?>
<!-- minmpc's MAVLink dialect: common.xml (as shipped with pymavlink, copied beside
     this file so that the dialect is self-contained) plus the messages a
     mixed-initiative SITL needs and common.xml lacks.  Source of truth for
     proto/mavlink_minmpc.py (generated: `python -m minmpc.proto.regen`).
     Frames and units: every position/velocity on the wire is NED / FRD (MAVLink's
     convention); minmpc.proto.frames converts to the model's ENU / FLU. -->
<mavlink>
  <include>common.xml</include>
  <version>3</version>
  <dialect>52</dialect>
  <enums>
    <enum name="MINMPC_SIM_STATE">
      <description>State of the quadrotor simulator process.</description>
      <entry value="0" name="MINMPC_SIM_STATE_WAITING">
        <description>Waiting for the first rotor command.</description>
      </entry>
      <entry value="1" name="MINMPC_SIM_STATE_RUNNING">
        <description>Integrating.</description>
      </entry>
      <entry value="2" name="MINMPC_SIM_STATE_FINISHED">
        <description>The scenario's duration has elapsed; no more steps.</description>
      </entry>
      <entry value="3" name="MINMPC_SIM_STATE_COLLIDED">
        <description>The vehicle hit an obstacle or left the arena; the run stops.</description>
      </entry>
      <entry value="4" name="MINMPC_SIM_STATE_FAILSAFE">
        <description>No rotor command within the command timeout (real-time mode): rotors hold hover torque, see docs.</description>
      </entry>
    </enum>
    <enum name="MINMPC_QP_STATUS">
      <description>Outcome of one RTI step (minmpc.ocp.SolveStatus).</description>
      <entry value="0" name="MINMPC_QP_STATUS_OK"/>
      <entry value="1" name="MINMPC_QP_STATUS_QP_FAILED"/>
      <entry value="2" name="MINMPC_QP_STATUS_NAN"/>
      <entry value="3" name="MINMPC_QP_STATUS_OVERRUN"/>
    </enum>
  </enums>
  <messages>
    <message id="52500" name="MINMPC_ROTOR_SPEED">
      <description>Rotor speeds and the torques being applied, rotors numbered as in the paper's eq 11 (1 front, 2 left, 3 back, 4 right in FLU).  Sent by the simulator with every ODOMETRY.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time.</field>
      <field type="float[4]" name="omega_khz">Rotor speeds Omega_1..4 [kHz].</field>
      <field type="float[4]" name="tau_nm">Rotor torques applied over the step that ends at time_usec [N.m].</field>
    </message>
    <message id="52501" name="MINMPC_BLEND">
      <description>The predicted-healthiness blender's output for one controller step (eqs 5-8).</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the step.</field>
      <field type="uint32_t" name="step">Controller step k.</field>
      <field type="float" name="ph_lambda">PH index lambda_k in (0, 1): 1 = pilot authority.</field>
      <field type="float" name="d_res" units="m">Eq 5 largest predicted residual.</field>
      <field type="float" name="d_max" units="m">Eq 6 min(d_res, r).</field>
      <field type="float" name="d_sat" units="m">Eq 7 Richards saturation.</field>
    </message>
    <message id="52502" name="MINMPC_COLLISION">
      <description>The simulated vehicle touched an obstacle or the arena boundary.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time.</field>
      <field type="int16_t" name="obstacle_index">Index of the obstacle in the scenario file, -1 for the arena.</field>
      <field type="float" name="clearance" units="m">Signed clearance (negative: penetration depth).</field>
      <field type="float" name="x" units="m">Position North (LOCAL_NED).</field>
      <field type="float" name="y" units="m">Position East (LOCAL_NED).</field>
      <field type="float" name="z" units="m">Position Down (LOCAL_NED).</field>
    </message>
    <message id="52503" name="MINMPC_SOLVER">
      <description>RTI timing and health of one controller step.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the step.</field>
      <field type="uint32_t" name="step">Controller step k.</field>
      <field type="uint32_t" name="prep_us" units="us">Preparation phase wall time.</field>
      <field type="uint32_t" name="feedback_us" units="us">Feedback phase wall time.</field>
      <field type="uint8_t" name="qp_status" enum="MINMPC_QP_STATUS">QP outcome.</field>
      <field type="uint8_t" name="qp_iter">HPIPM interior-point iterations.</field>
      <field type="uint32_t" name="failures">Solver failures so far.</field>
      <field type="uint32_t" name="overruns">Deadline overruns so far.</field>
    </message>
    <message id="52504" name="MINMPC_SIM_STATUS">
      <description>Simulator state, sent with every state update and at 1 Hz.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time.</field>
      <field type="uint32_t" name="step">Steps integrated so far.</field>
      <field type="uint8_t" name="state" enum="MINMPC_SIM_STATE">Simulator state.</field>
    </message>
    <message id="52505" name="MINMPC_ROTOR_PLAN">
      <description>The next stages of the controller's plan, sent right after a HIL_ACTUATOR_CONTROLS (real time only): a simulator that gets no newer command flies these, one per period, instead of holding the last command (a controller slower than its period sends a command every other period).  Superseded by the next HIL_ACTUATOR_CONTROLS; after the last stage the last one is held (until the command timeout's failsafe).</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time at which stage 1 starts (one period after the period the preceding command was computed for).</field>
      <field type="uint8_t" name="stages">Stages given, 1..4.</field>
      <field type="float[16]" name="controls">Stage s, rotor i at index 4 s + i: tau / tau_max in [-1, 1], rotors as in HIL_ACTUATOR_CONTROLS.</field>
    </message>
  </messages>
</mavlink>
