<?xml version="1.0" encoding="UTF-8"?>
<!-- Signal plan "actuated" (docs/DESIGN.md section 3): the phases of "paper" under SUMO's own
     vehicle-actuated control (tlLogic type "actuated"). SUMO places an induction loop on every
     approach lane and extends a green phase while vehicles keep arriving within max-gap
     seconds of each other, between its minDur and maxDur; fixed phases (yellow, all-red) keep
     their duration. The vehicles the loop hands to a driver are SUMO vehicles moved along
     their routes (closed_loop.py), so they occupy the detectors where the driver put them
     (tests/test_plans.py checks that the phases follow them).
     Link indices as in paper.add.xml:
       0 WB right (WBTR)   1 WB through (WBTR)   2 WB through (WBT)   3 WB left (WBL)
       4 NB right (NBTR)   5 NB through (NBTR)   6 NB left (NBL)
       7 EB right (EBTR)   8 EB through (EBTR)   9 EB through (EBT)  10 EB left (EBL) -->
<additional>
    <tlLogic id="C" type="actuated" programID="actuated" offset="0">
        <param key="max-gap" value="3.0"/>
        <param key="detector-gap" value="2.0"/>
        <param key="passing-time" value="2.0"/>
        <phase duration="12" minDur="5"  maxDur="20" state="rrrrrrrGGGG" name="EB leading protected left"/>
        <phase duration="3"  state="rrrrrrrGGGy" name="EBL yellow"/>
        <phase duration="40" minDur="10" maxDur="60" state="GGGgrrrGGGr" name="EW through, WBL permissive"/>
        <phase duration="4"  state="yyyyrrryyyr" name="EW yellow"/>
        <phase duration="2"  state="rrrrrrrrrrr" name="all red"/>
        <phase duration="25" minDur="8"  maxDur="40" state="rrrrGGGrrrr" name="NB split"/>
        <phase duration="4"  state="rrrryyyrrrr" name="NB yellow"/>
        <phase duration="2"  state="rrrrrrrrrrr" name="all red"/>
    </tlLogic>
</additional>
