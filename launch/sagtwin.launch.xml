<?xml version="1.0"?>
<!--
  The sagtwin_ros graph. Works with `ros2 launch sagtwin_ros sagtwin.launch.xml mode:=simulation`
  on a full ROS 2 install and with the project's own launcher (`sagtwin launch`), which reads
  the same file.

  tracking   : process (the simulated mill, a bag replay with source:=bag bag:=FILE, or replace it
               by a DCS bridge) ->
               expert, regulatory, narx_plant (forecast + prediction errors) -> detector ->
               retrain service of narx_plant; with supervisor:=true the supervisor node advises y^LIM
               (supervisor/advice, advisory/limits). Ends when the process has published its span (a
               crash of the process respawns it; its clean exit ends the launch).
  simulation : expert -> regulatory -> narx_plant -> expert, on their own topics, from instant
               start_index of the test set, for `hours` of plant time. Ends with narx_plant.
  Every run is recorded by the recorder to bag_dir/sagtwin_<start UTC>_<mode>.mcap.
  role:=edge / role:=compute split the graph over two hosts (the source and the recorder / the
  twin's nodes), which find each other over DDS; see the README ("Two hosts").

  The arguments marked "sagtwin launch" are read by the project's launcher only (ros2 launch
  respawns with the fixed respawn_delay and has no stall watchdog); see the README.
-->
<launch>
  <arg name="mode" default="tracking" description="tracking or simulation">
    <choice value="tracking"/>
    <choice value="simulation"/>
  </arg>
  <arg name="namespace" default="sag" description="namespace of every topic and node"/>
  <arg name="model_dir" default="runs/default/model" description="model directory (sagtwin identify)"/>
  <arg name="dataset" default="runs/default/dataset" description="data set (sagtwin prepare)"/>
  <arg name="scenario" default="nominal" description="tracking: scenario applied by the process"/>
  <arg name="source" default="dataset"
       description="tracking: dataset, simulation (raw 5-s samples) or bag (a replay of 'bag')"/>
  <arg name="measurements" default="process"
       description="tracking: who publishes process/sample: process (simulated mill, bag replay),
                    dcs_bridge (OPC UA client of a DCS) or none (a bridge of your own)">
    <choice value="process"/>
    <choice value="dcs_bridge"/>
    <choice value="none"/>
  </arg>
  <arg name="dcs_params" default="$(find-pkg-share sagtwin_ros)/config/dcs_bridge.yaml"
       description="measurements dcs_bridge: ROS parameters of the bridge (endpoint, tags, security)"/>
  <arg name="bag" default="" description="source bag: the MCAP / rosbag2 bag to replay"/>
  <arg name="bag_topic" default="process/sample"
       description="source bag: measurement topic(s) to read (suffix under any namespace, or /exact)"/>
  <arg name="start_s" default="0.0" description="source bag: replay from this many s after the bag start"/>
  <arg name="end_s" default="0.0" description="source bag: replay until this many s after it (0 = to the end)"/>
  <arg name="loop" default="false" description="source bag: replay again and again (times shifted)"/>
  <arg name="salvage" default="false" description="source bag: read what can be read of a damaged MCAP"/>
  <arg name="hours" default="24.0" description="plant hours to run"/>
  <arg name="rate" default="0.0" description="x real time (0 = as fast as the graph takes it)"/>
  <arg name="backfill_hours" default="0.0"
       description="with a rate: plant hours the source publishes first as fast as the graph takes them (the twin's warm-up)"/>
  <arg name="onset_fraction" default="0.25" description="scenario onset, fraction of the run"/>
  <arg name="seed" default="11" description="tracking, source simulation: the simulated plant's seed"/>
  <arg name="bag_dir" default="bags" description="where the recorder writes its MCAP"/>
  <arg name="hold" default="false"
       description="tracking, process source: start paused (e.g. to connect a viewer first); go on with
                    ros2 param set /sag/process hold false">
    <choice value="true"/>
    <choice value="false"/>
  </arg>
  <arg name="foxglove" default="false"
       description="the recorder also serves every recorded topic live to Foxglove or Lichtblick
                    (Foxglove WebSocket protocol, ros2msg schemas, CDR)">
    <choice value="true"/>
    <choice value="false"/>
  </arg>
  <arg name="foxglove_host" default="127.0.0.1" description="address the live view binds to"/>
  <arg name="foxglove_port" default="8765" description="TCP port of the live view (0: any free port)"/>
  <arg name="model_versions" default="$(var bag_dir)/model_versions/$(var namespace)"
       description="tracking: narx_plant's model version store (every accepted retrain and the live
                    one; a respawned narx_plant reloads the live version); empty = none"/>
  <arg name="resume_model" default="respawn"
       description="tracking: respawn (a respawned narx_plant reloads the live version; a new launch
                    starts from model_dir) or always (a new launch continues the live version too)"/>
  <arg name="respawn" default="true"
       description="respawn a crashed node (expert, regulatory, narx_plant, detector, the recorder and
                    the process, which resume where they stopped); never one that exited with a
                    configuration error (exit code 2)"/>
  <arg name="respawn_delay" default="0.5"
       description="s before the first respawn of a node; doubled for every consecutive crash"/>
  <arg name="respawn_max_delay" default="30.0"
       description="sagtwin launch: s, cap of the doubled respawn delay"/>
  <arg name="respawn_reset_after" default="60.0"
       description="sagtwin launch: s, a node that ran this long before it crashed starts again
                    at respawn_delay"/>
  <arg name="respawn_max_tries" default="10"
       description="sagtwin launch: consecutive respawns of a node before the launch gives up
                    (exit 1; 0 = never)"/>
  <arg name="stall_timeout" default="120.0"
       description="sagtwin launch: s (wall) without progress of the process node (samples
                    published) before the launch ends with exit 3; 0 = off. At least 4 sample
                    periods / rate are always allowed"/>
  <arg name="supervisor" default="false"
       description="tracking: start the supervisor node (y^LIM advised through the twin on
                    supervisor/advice and advisory/limits; the DCS bridge writes them only through its
                    whitelist and write_enabled)">
    <choice value="true"/>
    <choice value="false"/>
  </arg>
  <arg name="supervisor_plant" default="reference"
       description="supervisor: the simulated plant whose critical limits it takes when
                    config/supervisor.yaml sets none ('' for a real mill: set them there)"/>
  <arg name="role" default="all"
       description="the part of the graph this launch runs, for a graph split across hosts over DDS:
                    all; edge (the source: process or dcs_bridge, and the recorder) or compute (expert,
                    regulatory, narx_plant, detector, supervisor). The edge's source starts once the
                    compute nodes are active (their lifecycle services, over DDS)">
    <choice value="all"/>
    <choice value="edge"/>
    <choice value="compute"/>
  </arg>
  <arg name="params_file" default="$(find-pkg-share sagtwin_ros)/config/nodes.yaml"
       description="ROS parameters of the nodes"/>

  <!-- split across hosts, a node waits for the other launch's managed nodes only (the recorder is
       a plain node: the streams are TRANSIENT_LOCAL, so it gets their history when it matches) -->
  <let name="simulation_wait_for" value="[regulatory, narx_plant, recorder]"/>
  <let name="simulation_wait_for" value="[regulatory, narx_plant]" if="$(not-equals $(var role) all)"/>
  <let name="process_wait_for" value="[narx_plant, detector, expert, regulatory, recorder]"/>
  <let name="process_wait_for" value="[narx_plant, detector, expert, regulatory, recorder, supervisor]"
       if="$(var supervisor)"/>

  <group>
    <push-ros-namespace namespace="$(var namespace)"/>

    <node pkg="sagtwin_ros" exec="recorder" name="recorder" output="screen"
          respawn="$(var respawn)" respawn_delay="$(var respawn_delay)" if="$(not-equals $(var role) compute)">
      <param from="$(var params_file)"/>
      <param name="output_dir" value="$(var bag_dir)"/>
      <param name="mode" value="$(var mode)"/>
      <param name="foxglove" value="$(var foxglove)"/>
      <param name="foxglove_host" value="$(var foxglove_host)"/>
      <param name="foxglove_port" value="$(var foxglove_port)"/>
    </node>

    <node pkg="sagtwin_ros" exec="expert" name="expert" output="screen"
          respawn="$(var respawn)" respawn_delay="$(var respawn_delay)" if="$(eval &quot;'$(var mode)' == 'tracking' and '$(var role)' != 'edge'&quot;)">
      <param from="$(var params_file)"/>
      <param name="model_dir" value="$(var model_dir)"/>
      <param name="use_sim_time" value="true"/>
    </node>

    <node pkg="sagtwin_ros" exec="expert_simulation" name="expert" output="screen"
          respawn="$(var respawn)" respawn_delay="$(var respawn_delay)" if="$(eval &quot;'$(var mode)' == 'simulation' and '$(var role)' != 'edge'&quot;)">
      <param from="$(var params_file)"/>
      <param name="model_dir" value="$(var model_dir)"/>
      <param name="dataset" value="$(var dataset)"/>
      <param name="hours" value="$(var hours)"/>
      <param name="wait_for" value="$(var simulation_wait_for)"/>
      <param name="use_sim_time" value="true"/>
    </node>

    <node pkg="sagtwin_ros" exec="regulatory" name="regulatory" output="screen"
          respawn="$(var respawn)" respawn_delay="$(var respawn_delay)" if="$(eval &quot;'$(var mode)' == 'tracking' and '$(var role)' != 'edge'&quot;)">
      <param from="$(var params_file)"/>
      <param name="model_dir" value="$(var model_dir)"/>
      <param name="use_sim_time" value="true"/>
    </node>

    <node pkg="sagtwin_ros" exec="regulatory_simulation" name="regulatory" output="screen"
          respawn="$(var respawn)" respawn_delay="$(var respawn_delay)" if="$(eval &quot;'$(var mode)' == 'simulation' and '$(var role)' != 'edge'&quot;)">
      <param from="$(var params_file)"/>
      <param name="model_dir" value="$(var model_dir)"/>
      <param name="dataset" value="$(var dataset)"/>
      <param name="hours" value="$(var hours)"/>
      <param name="use_sim_time" value="true"/>
    </node>

    <node pkg="sagtwin_ros" exec="narx_plant" name="narx_plant" output="screen"
          respawn="$(var respawn)" respawn_delay="$(var respawn_delay)" if="$(eval &quot;'$(var mode)' == 'tracking' and '$(var role)' != 'edge'&quot;)">
      <param from="$(var params_file)"/>
      <param name="model_dir" value="$(var model_dir)"/>
      <param name="versions_dir" value="$(var model_versions)"/>
      <param name="resume_model" value="$(var resume_model)"/>
      <param name="use_sim_time" value="true"/>
    </node>

    <node pkg="sagtwin_ros" exec="narx_plant_simulation" name="narx_plant" output="screen" on_exit="shutdown"
          if="$(eval &quot;'$(var mode)' == 'simulation' and '$(var role)' != 'edge'&quot;)">
      <param from="$(var params_file)"/>
      <param name="model_dir" value="$(var model_dir)"/>
      <param name="dataset" value="$(var dataset)"/>
      <param name="hours" value="$(var hours)"/>
      <param name="rate" value="$(var rate)"/>
    </node>

    <node pkg="sagtwin_ros" exec="detector" name="detector" output="screen"
          respawn="$(var respawn)" respawn_delay="$(var respawn_delay)"
          if="$(eval &quot;'$(var mode)' == 'tracking' and '$(var role)' != 'edge'&quot;)">
      <param from="$(var params_file)"/>
      <param name="model_dir" value="$(var model_dir)"/>
      <param name="dataset" value="$(var dataset)"/>
      <param name="use_sim_time" value="true"/>
    </node>

    <node pkg="sagtwin_ros" exec="supervisor" name="supervisor" output="screen"
          respawn="$(var respawn)" respawn_delay="$(var respawn_delay)"
          if="$(eval &quot;'$(var mode)' == 'tracking' and '$(var supervisor)' == 'true' and '$(var role)' != 'edge'&quot;)">
      <param from="$(var params_file)"/>
      <param name="model_dir" value="$(var model_dir)"/>
      <param name="dataset" value="$(var dataset)"/>
      <param name="versions_dir" value="$(var model_versions)"/>
      <param name="plant" value="$(var supervisor_plant)"/>
      <param name="use_sim_time" value="true"/>
    </node>

    <node pkg="sagtwin_ros" exec="dcs_bridge" name="dcs_bridge" output="screen" respawn="true"
          respawn_delay="2.0"
          if="$(eval &quot;'$(var mode)' == 'tracking' and '$(var measurements)' == 'dcs_bridge' and '$(var role)' != 'compute'&quot;)">
      <param from="$(var dcs_params)"/>
    </node>

    <node pkg="sagtwin_ros" exec="process" name="process" output="screen" on_exit="shutdown"
          respawn="$(var respawn)" respawn_delay="$(var respawn_delay)"
          if="$(eval &quot;'$(var mode)' == 'tracking' and '$(var measurements)' == 'process' and '$(var role)' != 'compute'&quot;)">
      <param from="$(var params_file)"/>
      <param name="source" value="$(var source)"/>
      <param name="dataset" value="$(var dataset)"/>
      <param name="scenario" value="$(var scenario)"/>
      <param name="hours" value="$(var hours)"/>
      <param name="rate" value="$(var rate)"/>
      <param name="backfill_hours" value="$(var backfill_hours)"/>
      <param name="onset_fraction" value="$(var onset_fraction)"/>
      <param name="seed" value="$(var seed)"/>
      <param name="bag" value="$(var bag)"/>
      <param name="bag_topic" value="$(var bag_topic)"/>
      <param name="model_dir" value="$(var model_dir)"/>
      <param name="start_s" value="$(var start_s)"/>
      <param name="end_s" value="$(var end_s)"/>
      <param name="loop" value="$(var loop)"/>
      <param name="hold" value="$(var hold)"/>
      <param name="salvage" value="$(var salvage)"/>
      <param name="wait_for" value="$(var process_wait_for)"/>
      <param name="ack_supervisor" value="$(var supervisor)"/>
    </node>
  </group>
</launch>
