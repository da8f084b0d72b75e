<?xml version="1.0" encoding="UTF-8"?>
<!-- W University Ave @ NW 17th St, Gainesville FL, rebuilt by hand (DESIGN.md section 3).
     Junction centre at (0, 0), x east, y north; legs 250 m long. -->
<nodes>
    <node id="C" x="0.0" y="0.0" type="traffic_light" tl="C"/>
    <node id="W" x="-250.0" y="0.0" type="dead_end"/>
    <node id="E" x="250.0" y="0.0" type="dead_end"/>
    <node id="S" x="0.0" y="-250.0" type="dead_end"/>
    <node id="N" x="0.0" y="250.0" type="dead_end"/>
</nodes>
