<?xml version="1.0" encoding="UTF-8"?>
<!-- University Ave (east-west) 30 mph = 13.41 m/s; NW 17th St (north-south) 25 mph = 11.18 m/s.
     Lane index 0 is the rightmost lane; every lane is 3.2 m wide.
     North of the junction 17th St is one-way northbound: there is no southbound approach. -->
<edges>
    <edge id="EB_in"  from="W" to="C" numLanes="3" speed="13.41" width="3.2"/>
    <edge id="EB_out" from="C" to="E" numLanes="2" speed="13.41" width="3.2"/>
    <edge id="WB_in"  from="E" to="C" numLanes="3" speed="13.41" width="3.2"/>
    <edge id="WB_out" from="C" to="W" numLanes="2" speed="13.41" width="3.2"/>
    <edge id="NB_in"  from="S" to="C" numLanes="2" speed="11.18" width="3.2"/>
    <edge id="SB_out" from="C" to="S" numLanes="1" speed="11.18" width="3.2"/>
    <edge id="NB_out" from="C" to="N" numLanes="2" speed="11.18" width="3.2"/>
</edges>
