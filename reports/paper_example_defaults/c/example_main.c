/*
 * example_main.c -- demo of ccm_control for plant "cstr".
 *
 * Reads groups of 7 numbers from stdin,
 *   x[2] x_ref[2] u_ref[1] r_hat[2]
 * (whitespace separated; "nan", "inf" accepted), and prints for each group
 *   code u[0 .. 0]
 * Build: make   (or: cc -std=c99 -O2 -o example example_main.c ccm_controller.c -lm)
 * Try:   echo "0.6 0.5 0.7 0.62 0 2.1375 2.3565" | ./example
 */
#include <stdio.h>

#include "ccm_controller.h"

int main(void) {
  double in[2 * CCM_NX + CCM_NU + CCM_NR], u[CCM_NU];
  int i, code;
  for (;;) {
    for (i = 0; i < 2 * CCM_NX + CCM_NU + CCM_NR; ++i) {
      if (scanf("%lf", &in[i]) != 1) return i == 0 ? 0 : 1;
    }
    code = ccm_control(in, in + CCM_NX, in + 2 * CCM_NX, in + 2 * CCM_NX + CCM_NU, u);
    printf("%d", code);
    for (i = 0; i < CCM_NU; ++i) printf(" %.17g", u[i]);
    printf("\n");
  }
}
