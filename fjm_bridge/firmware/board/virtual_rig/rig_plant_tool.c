/* Host tool for the tests: reads "u_volts d_nm dt_us" lines, prints "link_counts motor_counts x1 x2 x3 x4". */
#include <stdio.h>

#include "rig_plant.h"

int main(void)
{
    rig_plant_t p;
    double u, d;
    unsigned long dt;
    rig_plant_init(&p);
    while (scanf("%lf %lf %lu", &u, &d, &dt) == 3) {
        rig_plant_advance(&p, (float)u, (float)d, (uint32_t)dt);
        printf("%ld %ld %.9g %.9g %.9g %.9g\n", (long)rig_link_counts(&p), (long)rig_motor_counts(&p),
               (double)p.x[0], (double)p.x[1], (double)p.x[2], (double)p.x[3]);
    }
    return 0;
}
