<?xml version="1.0" encoding="UTF-8"?>
<?xml-stylesheet type="text/xsl" href="nxdlformat.xsl"?>
<!--
  NXmicrobrdf: the application definition of microbrdf session files (format 2).
  Written by app/session/layout.py; checked by app/session/nxcheck.py
  (python -m app.session.nxcheck SESSION.h5) in tests/app/test_session_nexus.py.
  Prose: docs/session-format.md.
-->
<definition xmlns="http://definition.nexusformat.org/nxdl/3.1"
            xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
            xsi:schemaLocation="http://definition.nexusformat.org/nxdl/3.1 ../nxdl.xsd"
            name="NXmicrobrdf" extends="NXobject" type="group" category="application">
  <symbols>
    <doc>The dimensions of the session's arrays.</doc>
    <symbol name="nP"><doc>points stored (rows, in measuring order)</doc></symbol>
    <symbol name="nQ"><doc>points planned</doc></symbol>
    <symbol name="nT"><doc>plane tilts theta of the plan</doc></symbol>
    <symbol name="nG"><doc>grid angles phi = s, 2s, ..., 180 - s of the plan's step s</doc></symbol>
  </symbols>
  <doc>
    An in-plane BRDF measurement on a servo goniometer: the light arm at phi_i, the detector
    arm at phi_r, the sample tilted so that the plane of incidence is at theta (degrees, 90 =
    the xz plane). Every point keeps its raw detector reading (signal, dark, lamp output); a
    reference calibration converts it into the flatland BRDF (1/rad) and the visible facet
    measure V (per unit profile width), which the default plot shows as a map on
    phi_i x phi_r, one image per plane theta.
  </doc>
  <group type="NXentry">
    <attribute name="default"><doc>"V_map" for a plan on a grid, else "data"</doc></attribute>
    <field name="definition" type="NX_CHAR">
      <doc>the application definition</doc>
      <attribute name="version"/>
      <enumeration><item value="NXmicrobrdf"/></enumeration>
    </field>
    <field name="format_version" type="NX_INT" units="NX_DIMENSIONLESS">
      <doc>the session layout version (2)</doc>
    </field>
    <field name="program_name" type="NX_CHAR">
      <attribute name="version"><doc>the writer's version</doc></attribute>
    </field>
    <field name="title" type="NX_CHAR"><doc>the plan's name</doc></field>
    <field name="start_time" type="NX_DATE_TIME"/>
    <field name="end_time" type="NX_CHAR"><doc>ISO 8601; empty until the writer closes</doc></field>
    <field name="exit_status" type="NX_CHAR">
      <enumeration>
        <item value="running"/><item value="success"/><item value="aborted"/><item value="failed"/>
      </enumeration>
    </field>
    <field name="exit_reason" type="NX_CHAR"/>
    <field name="metadata" type="NX_CHAR"><doc>JSON text</doc></field>
    <group type="NXinstrument" name="instrument">
      <field name="config" type="NX_CHAR"><doc>the instrument config (TOML) of the run</doc></field>
      <group type="NXsource" name="source">
        <doc>the lamp</doc>
        <field name="name" type="NX_CHAR"/>
        <field name="probe" type="NX_CHAR">
          <enumeration><item value="visible light"/></enumeration>
        </field>
        <field name="intensity_setpoint" type="NX_FLOAT" units="NX_DIMENSIONLESS"/>
      </group>
      <group type="NXdetector" name="detector">
        <doc>the picoammeter reading the photodiode, and its angular acceptance</doc>
        <field name="nplc" type="NX_FLOAT" units="NX_DIMENSIONLESS"/>
        <field name="count_time" type="NX_FLOAT" units="NX_TIME"/>
        <field name="range_mode" type="NX_CHAR">
          <enumeration><item value="auto"/><item value="fixed"/></enumeration>
        </field>
        <field name="range" type="NX_FLOAT" units="NX_CURRENT"><doc>NaN: auto range</doc></field>
        <field name="acceptance_angle" type="NX_FLOAT" units="NX_ANGLE"/>
      </group>
      <group type="NXpositioner" name="light_arm">
        <field name="name" type="NX_CHAR"><enumeration><item value="phi_i"/></enumeration></field>
        <field name="soft_limit_min" type="NX_FLOAT" units="NX_ANGLE"/>
        <field name="soft_limit_max" type="NX_FLOAT" units="NX_ANGLE"/>
        <field name="zero_offset" type="NX_FLOAT" units="NX_ANGLE">
          <doc>arm angle at the servo's mid-range (from the mirror-zero calibration)</doc>
        </field>
      </group>
      <group type="NXpositioner" name="detector_arm">
        <field name="name" type="NX_CHAR"><enumeration><item value="phi_r"/></enumeration></field>
        <field name="soft_limit_min" type="NX_FLOAT" units="NX_ANGLE"/>
        <field name="soft_limit_max" type="NX_FLOAT" units="NX_ANGLE"/>
        <field name="zero_offset" type="NX_FLOAT" units="NX_ANGLE"/>
      </group>
      <group type="NXpositioner" name="tilt">
        <field name="name" type="NX_CHAR"><enumeration><item value="theta"/></enumeration></field>
        <field name="soft_limit_min" type="NX_FLOAT" units="NX_ANGLE"/>
        <field name="soft_limit_max" type="NX_FLOAT" units="NX_ANGLE"/>
        <field name="zero_offset" type="NX_FLOAT" units="NX_ANGLE"/>
      </group>
    </group>
    <group type="NXsample" name="sample">
      <field name="name" type="NX_CHAR"/>
      <field name="profile_file_name" type="NX_CHAR" minOccurs="0">
        <doc>the profile file's name when its data could not be read to embed them (a
        format-1 session upgraded on a machine without the file)</doc>
      </field>
      <group type="NXdata" name="profile" minOccurs="0">
        <doc>the sample's cross-section, embedded from its profile file</doc>
        <attribute name="file_name"><doc>the profile file's name (no folder)</doc></attribute>
        <attribute name="periodic" optional="true"><doc>1: one period of a periodic profile
        (the file declared it), 0: a finite profile; absent in files written before it was
        stored</doc></attribute>
        <field name="x" type="NX_FLOAT" units="NX_DIMENSIONLESS"/>
        <field name="z" type="NX_FLOAT" units="NX_DIMENSIONLESS"/>
      </group>
    </group>
    <group type="NXcollection" name="plan">
      <field name="name" type="NX_CHAR"/>
      <field name="toml" type="NX_CHAR"/>
      <field name="step" type="NX_FLOAT" units="NX_ANGLE"><doc>NaN for a point list</doc></field>
      <field name="theta_planes" type="NX_FLOAT" units="NX_ANGLE"/>
      <field name="index" type="NX_INT" units="NX_DIMENSIONLESS"/>
      <field name="theta" type="NX_FLOAT" units="NX_ANGLE"/>
      <field name="phi_i" type="NX_FLOAT" units="NX_ANGLE"/>
      <field name="phi_r" type="NX_FLOAT" units="NX_ANGLE"/>
      <field name="reachable" type="NX_BOOLEAN"/>
      <field name="reason" type="NX_CHAR"/>
    </group>
    <group type="NXcollection" name="calibration">
      <doc>one group per calibration record (dark, reference, ...), a copy of the store's</doc>
    </group>
    <group type="NXprocess" name="calibration_applied">
      <doc>the conversion of the raw readings into brdf and V: empty strings when none</doc>
      <field name="program" type="NX_CHAR"/>
      <field name="version" type="NX_CHAR"/>
      <field name="date" type="NX_CHAR"/>
      <field name="reference" type="NX_CHAR"><doc>creation time of the reference record</doc></field>
      <field name="dark" type="NX_CHAR"/>
      <field name="source" type="NX_CHAR"><doc>acquisition, --reference FILE or --from STORE</doc></field>
      <field name="history" type="NX_CHAR"><doc>JSON list, every application</doc></field>
    </group>
    <group type="NXdata" name="data">
      <doc>the raw detector readings, one row a point (with brdf and V as auxiliary signals)</doc>
      <attribute name="signal"><enumeration><item value="signal"/></enumeration></attribute>
      <attribute name="axes"/>
      <field name="plan_index" type="NX_INT" units="NX_DIMENSIONLESS">
        <doc>index of the point in the plan&apos;s canonical order (units: 1)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="theta" type="NX_FLOAT" units="NX_ANGLE">
        <doc>commanded plane tilt (units: deg)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="phi_i" type="NX_FLOAT" units="NX_ANGLE">
        <doc>commanded light arm angle (units: deg)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="phi_r" type="NX_FLOAT" units="NX_ANGLE">
        <doc>commanded detector arm angle (units: deg)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="theta_measured" type="NX_FLOAT" units="NX_ANGLE">
        <doc>measured tilt after the move (units: deg)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="phi_i_measured" type="NX_FLOAT" units="NX_ANGLE">
        <doc>measured light arm angle after the move (units: deg)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="phi_r_measured" type="NX_FLOAT" units="NX_ANGLE">
        <doc>measured detector arm angle after the move (units: deg)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="signal" type="NX_FLOAT" units="NX_CURRENT">
        <doc>raw mean detector current (units: A)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="signal_std" type="NX_FLOAT" units="NX_CURRENT">
        <doc>standard deviation of the detector samples (units: A)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="n_average" type="NX_INT" units="NX_DIMENSIONLESS">
        <doc>detector samples averaged (units: 1)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="dark" type="NX_FLOAT" units="NX_CURRENT">
        <doc>dark current to subtract from signal (units: A)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="lamp_output" type="NX_FLOAT" units="NX_DIMENSIONLESS">
        <doc>lamp output fraction when read (units: 1)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="time" type="NX_FLOAT" units="NX_TIME">
        <doc>Unix time of the reading (units: s)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="status" type="NX_INT" units="NX_DIMENSIONLESS">
        <doc>0 ok, 1 detector overflow (value unusable) (units: 1)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="brdf" type="NX_FLOAT" units="NX_ANY">
        <doc>flatland BRDF (units: 1/rad)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
      <field name="V" type="NX_FLOAT" units="NX_DIMENSIONLESS">
        <doc>visible facet length per unit profile width (units: 1)</doc>
        <dimensions rank="1"><dim index="1" value="nP"/></dimensions>
      </field>
    </group>
    <group type="NXdata" name="V_map" minOccurs="0">
      <doc>V on the grid, per plane: the default plot (absent for a point-list plan)</doc>
      <attribute name="signal"><enumeration><item value="V"/></enumeration></attribute>
      <attribute name="axes"/>
      <attribute name="theta_indices"/>
      <attribute name="phi_i_indices"/>
      <attribute name="phi_r_indices"/>
      <field name="V" type="NX_FLOAT" units="NX_DIMENSIONLESS">
        <dimensions rank="3">
          <dim index="1" value="nT"/><dim index="2" value="nG"/><dim index="3" value="nG"/>
        </dimensions>
      </field>
      <field name="theta" type="NX_FLOAT" units="NX_ANGLE"/>
      <field name="phi_i" type="NX_FLOAT" units="NX_ANGLE"/>
      <field name="phi_r" type="NX_FLOAT" units="NX_ANGLE"/>
    </group>
    <group type="NXdata" name="brdf_map" minOccurs="0">
      <doc>the flatland BRDF on the grid, per plane</doc>
      <attribute name="signal"><enumeration><item value="brdf"/></enumeration></attribute>
      <attribute name="axes"/>
      <field name="brdf" type="NX_FLOAT" units="NX_ANY">
        <dimensions rank="3">
          <dim index="1" value="nT"/><dim index="2" value="nG"/><dim index="3" value="nG"/>
        </dimensions>
      </field>
      <field name="theta" type="NX_FLOAT" units="NX_ANGLE"/>
      <field name="phi_i" type="NX_FLOAT" units="NX_ANGLE"/>
      <field name="phi_r" type="NX_FLOAT" units="NX_ANGLE"/>
    </group>
    <group type="NXcollection" name="estimates">
      <field name="point_count" type="NX_INT" units="NX_DIMENSIONLESS"/>
      <field name="time" type="NX_FLOAT" units="NX_TIME"/>
      <field name="theta" type="NX_FLOAT" units="NX_ANGLE"/>
      <field name="offset" type="NX_INT" units="NX_DIMENSIONLESS"/>
      <field name="length" type="NX_INT" units="NX_DIMENSIONLESS"/>
      <field name="residual_rms" type="NX_FLOAT" units="NX_DIMENSIONLESS"/>
      <field name="x" type="NX_FLOAT" units="NX_DIMENSIONLESS"/>
      <field name="z" type="NX_FLOAT" units="NX_DIMENSIONLESS"/>
    </group>
    <group type="NXcollection" name="log">
      <field name="time" type="NX_FLOAT" units="NX_TIME"/>
      <field name="level" type="NX_CHAR"/>
      <field name="message" type="NX_CHAR"/>
    </group>
  </group>
</definition>
