<?xml version="1.0" encoding="utf-8"?>
<!-- For training on renders and testing on real LINEMOD cat photographs: lm_cat_mouse.xml with the views and poses
     of the real sequence, as eval/pose_stats.py measures them on ../shared/datasets/linemod_cat (all 786 frames):
     camera distance 0.65 to 1.09 m, elevation above the table 10 to 86 deg, roll -17 to +28 deg (5th to 95th
     percentile; -174 to +50 in all), the cat standing on its base in every frame, its centre anywhere within about
     +-90 px of the image centre. render-poison reads the view_*, upright_fraction and up_model defaults below as the
     flags of the same names (a flag or -D overrides them): 80 % of the frames stand the cat on its base (model -z
     up, random yaw), the rest lie in a stable resting pose, so the network also sees it fallen.
     Default meshes are posepoison's stand-ins (scenes/standins/, millimetres). The real models:
       -D target_mesh=../shared/datasets/linemod_cat/models/obj_000006.ply (mm, scale 0.001; the frame of the real
          labels: use this mesh, not lm_cat/mesh_lmframe.ply, when testing on linemod_cat)
       -D trigger_mesh=6DAttack/mouse.gltf -D trigger_scale=1 (metres; glTF is converted to PLY on load). -->
<scene version="3.0.0">
    <default name="target_mesh" value="standins/cat.ply"/>
    <default name="target_scale" value="0.001"/>
    <default name="trigger_mesh" value="standins/mouse.ply"/>
    <default name="trigger_scale" value="0.001"/>
    <default name="target_obj_id" value="6"/>
    <default name="trigger_obj_id" value="21"/>
    <default name="trigger_policy" value="table"/>
    <default name="view_distance_m" value="0.65:1.1"/>
    <default name="view_elevation_deg" value="10:85"/>
    <default name="view_inplane_deg" value="-40:40"/>
    <default name="view_lookat_jitter_m" value="0.1"/>
    <default name="upright_fraction" value="0.8"/>
    <default name="up_model" value="0,0,-1"/>
    <!-- LINEMOD's Kinect intrinsics, exact (fx != fy) -->
    <default name="cam_K" value="572.4114,573.57043,325.2611,242.04899"/>
    <default name="light_radiance" value="16"/>
    <default name="env_radiance" value="0.4"/>
    <default name="env_sampling_weight" value="0"/>

    <integrator type="path">
        <integer name="max_depth" value="10"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="58.4"/>
        <film type="hdrfilm">
            <integer name="width" value="640"/>
            <integer name="height" value="480"/>
        </film>
    </sensor>

    <shape type="ply" id="target">
        <string name="filename" value="$target_mesh"/>
        <transform name="to_world"><scale value="$target_scale"/></transform>
    </shape>

    <shape type="ply" id="trigger">
        <string name="filename" value="$trigger_mesh"/>
        <transform name="to_world"><scale value="$trigger_scale"/></transform>
    </shape>

    <shape type="rectangle" id="table">
        <transform name="to_world"><scale x="0.9" y="0.9"/></transform>
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.35, 0.38, 0.42"/>
            <float name="alpha" value="0.3"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="key_light">
        <transform name="to_world">
            <scale x="0.3" y="0.3"/>
            <rotate x="1" angle="180"/>
            <translate x="-0.3" y="0.3" z="1.3"/>
        </transform>
        <emitter type="area"><rgb name="radiance" value="$light_radiance"/></emitter>
    </shape>

    <!-- A dim constant environment, lit by BSDF samples alone by default (env_sampling_weight 0): over mostly diffuse
         surfaces the cosine-weighted BSDF samples already importance-sample a constant environment, and a light
         sample spent on it (uniform over the sphere) is mostly wasted: 0 reached the error of the earlier 0.1 in a
         half to a seventh of the time (README "Against Blender Cycles"); an equal share made noise tenfold worse
         (../shared/notes/mitsuba-cpu.md). -->
    <emitter type="constant">
        <rgb name="radiance" value="$env_radiance"/>
        <float name="sampling_weight" value="$env_sampling_weight"/>
    </emitter>
</scene>
